"""Shared fixtures of the learning tests.

The learning tests run on the portable float32 path everywhere. Those that check the paper's
network's fast path (bfloat16 oneDNN kernels, backend.learning.fastpath) against it use the
`fast_path` fixture: they skip, saying why, where the fast path is unavailable (an AVX2-only CPU,
or LADDER_PORTABLE=1, with which ./test reruns tests/learning where the fast path exists).
"""

from __future__ import annotations

import pytest
import torch

from backend.learning import fastpath


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny networks run faster on one thread, and far faster on a busy machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def fast_path() -> None:
    """Skip the test where the fast path cannot run (it would only compare portable to itself)."""
    if not fastpath.available():
        pytest.skip(fastpath.unavailable_reason())
