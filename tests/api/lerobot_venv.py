"""A virtual environment with Hugging Face's `lerobot`, to load Ladder's LeRobot exports with
LeRobot's own LeRobotDataset (as benchmarks/sim.py keeps gym-pusht in a venv of its own).

lerobot cannot share the project's environment: lerobot 0.4.4 (the newest for Python 3.11) pins
torch<2.11 and numpy<2.3, and pulls in wandb, rerun and diffusers for its robots and policies.
So the venv gets only what `lerobot.datasets` imports, lerobot itself with --no-deps, and the
project's CPU torch (torch==2.13.0): pip must never swap in a CUDA torch.

PyPI's torchvision is built against CUDA torch, so its C extension does not load beside CPU torch,
and its import then fails registering a fake kernel for `torchvision::nms`. LeRobotDataset uses
only torchvision's pure-Python transforms for image datasets, so LOAD_PREAMBLE declares that
op's schema (it is never called) before anything imports torchvision.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

# Outside the checkout, so that CI's fresh clones reuse it (it is 1.5 GB, minutes to build).
VENV = Path(
    os.environ.get("LADDER_LEROBOT_VENV", Path.home() / ".cache" / "ladder" / "venv-lerobot-0.4.4")
)
REQUIREMENTS = [
    "torch==2.13.0",  # the project's CPU build (pip finds it on disk); never a CUDA one
    "torchvision==0.28.0",  # the release that goes with torch 2.13
    "numpy>=2,<2.3",
    "pandas>=2,<3",
    "pyarrow>=21",
    "datasets>=4,<5",
    "huggingface-hub>=0.34.2,<0.36",
    "av>=15,<16",
    "accelerate>=1.10,<2",
    "draccus==0.10.0",
    "jsonlines>=4,<5",
    "packaging",
    "pillow",
]
LEROBOT = "lerobot==0.4.4"
CHECK = "import lerobot, datasets, pyarrow; assert lerobot.__version__ == '0.4.4'"

LOAD_PREAMBLE = """
import torch
_tv = torch.library.Library("torchvision", "DEF")
_tv.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
_tv.define("qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
"""


def lerobot_python() -> tuple[Path | None, str]:
    """(the venv's python, "") once lerobot is installed there, or (None, why not).

    LADDER_LEROBOT_VENV puts the venv elsewhere; LADDER_LEROBOT_PYTHON names another
    interpreter with lerobot to use instead; LADDER_NO_LEROBOT=1 skips (the reason says so)."""
    if os.environ.get("LADDER_NO_LEROBOT"):
        return None, "LADDER_NO_LEROBOT is set"
    given = os.environ.get("LADDER_LEROBOT_PYTHON")
    python = Path(given) if given else VENV / "bin" / "python"
    check = [str(python), "-c", LOAD_PREAMBLE + CHECK]
    if python.exists() and subprocess.run(check, capture_output=True).returncode == 0:
        return python, ""
    if given:
        return None, f"LADDER_LEROBOT_PYTHON={given} has no lerobot 0.4.4"
    print(f"creating {VENV} with {LEROBOT} (first use only, a few minutes)", file=sys.stderr)
    pip = [str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    steps = [
        [sys.executable, "-m", "venv", "--clear", str(VENV)],  # also over a broken one
        [*pip, *REQUIREMENTS],
        [*pip, "--no-deps", LEROBOT],
    ]
    for step in steps:
        try:  # bounded: a slow package index must not hold the suite for half an hour
            done = subprocess.run(step, capture_output=True, text=True, timeout=600)
        except subprocess.TimeoutExpired:
            return None, f"installing lerobot into {VENV} took over 10 minutes: {step[-1]}"
        if done.returncode != 0:
            tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["?"]
            return None, f"could not install lerobot into {VENV}: {tail[0]}"
    if subprocess.run(check, capture_output=True).returncode != 0:
        return None, f"lerobot does not import in {VENV}"
    return python, ""
