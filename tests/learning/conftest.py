"""Shared fixtures of the learning tests.

The learning tests run on the portable float32 path everywhere. Those that check the paper's
network's fast path (bfloat16 oneDNN kernels, backend.learning.fastpath) against it use the
`fast_path` fixture: they skip, saying why, where the fast path is unavailable (an AVX2-only CPU,
or LADDER_PORTABLE=1, with which ./test reruns tests/learning where the fast path exists).
"""

from __future__ import annotations

import pytest

from backend.learning import fastpath

_KERNEL_FLAGS = ("avx512bw", "avx512vl", "avx512dq", "avx_ne_convert", "amx_bf16")


def cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            return {w for line in f if line.startswith("flags") for w in line.split()[2:]}
    except OSError:
        return set()


def fast_path_unavailable_reason() -> str:
    if fastpath.portable_forced():
        return f"fast path forced off by {fastpath.PORTABLE_ENV}=1"
    have = sorted(cpu_flags() & set(_KERNEL_FLAGS)) or ["none of them"]
    return (
        "fast path unavailable on this CPU/torch: oneDNN's bf16 kernels need AVX-512 BW/VL/DQ "
        f"or AVX-NE-CONVERT (this CPU has {', '.join(have)})"
    )


@pytest.fixture
def fast_path() -> None:
    """Skip the test where the fast path cannot run (it would only compare portable to itself)."""
    if not fastpath.available():
        pytest.skip(fast_path_unavailable_reason())
