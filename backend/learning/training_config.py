"""How to train (`TrainingConfig`), apart from the training itself (backend.learning.training):
the run specification and everything that validates one import this without torch."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

OPTIMIZERS: tuple[str, ...] = ("adam", "sgd")
# "l2": the paper's squared error (the labels' mean where they disagree); "l1": absolute error
# (their median; measured worse in experiments/architecture: most labels are "hold", so is it).
LOSSES: tuple[str, ...] = ("l2", "l1")
PATHS: tuple[str, ...] = ("fast", "portable")
DEFAULT_LR: dict[str, float] = {"sgd": 0.003, "adam": 1e-3}


@dataclass
class TrainingConfig:
    """How to train. lr None means the optimizer's default (DEFAULT_LR)."""

    iterations: int | None = None  # None: from epochs, within [min_iterations, max_iterations]
    epochs: float = 30.0
    min_iterations: int = 200
    max_iterations: int = 1500
    batch_size: int = 64
    optimizer: str = "adam"  # "adam" or "sgd" (momentum, as in the paper)
    lr: float | None = None
    momentum: float = 0.9  # sgd only
    weight_decay: float = 0.0
    rotation_weight: float = 1.0
    hold_weight: float = 0.3  # experiments/architecture: 0.3 ranked above 1 on validation
    loss: str = "l2"  # one of LOSSES
    # Random shifts of each keypoint network's training frame by up to this many pixels of its
    # (pooled) input, edges repeated (DrQ's augmentation; 0: none; the paper's network has
    # none). experiments/architecture: 4 ranked above 0, 2 and 8 on validation (3 seeds; 8: 2).
    shift: int = 4
    # Networks with turn_candidates: the weight of the cross-entropy between their choice among
    # the candidate turns and the turn the labels ask for from each frame on (hindsight_turns);
    # 0: the turntable's label alone teaches the choice (experiments/architecture: 1 scored 0.85
    # against 0's 1.20 on validation, 3 seeds).
    turn_choice_weight: float = 0.0
    seed: int = 0
    progress: bool = True
    path: str = "fast"  # "fast" or "portable" (see module doc)

    def __post_init__(self) -> None:
        if self.iterations is not None and (not _is_int(self.iterations) or self.iterations < 1):
            raise ValueError(f"iterations must be an integer >= 1, got {self.iterations!r}")
        for name in ("min_iterations", "max_iterations", "batch_size"):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.max_iterations < self.min_iterations:
            raise ValueError(
                f"max_iterations ({self.max_iterations}) must be >= min_iterations "
                f"({self.min_iterations})"
            )
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(
                f"unknown optimizer {self.optimizer!r}; expected one of {', '.join(OPTIMIZERS)}"
            )
        for name in ("epochs", "lr"):
            value = getattr(self, name)
            if value is None and name == "lr":
                continue
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not (isinstance(self.momentum, int | float) and 0 <= self.momentum < 1):
            raise ValueError(f"momentum must be in [0, 1), got {self.momentum!r}")
        for name in ("weight_decay", "rotation_weight", "hold_weight", "turn_choice_weight"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if not _is_int(self.shift) or not 0 <= self.shift <= 16:
            raise ValueError(f"shift must be an integer in 0-16, got {self.shift!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"unknown loss {self.loss!r}; expected one of {', '.join(LOSSES)}")
        if not _is_int(self.seed):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        if self.path not in PATHS:
            raise ValueError(
                f"unknown training path {self.path!r}; expected one of {', '.join(PATHS)}"
            )

    @property
    def learning_rate(self) -> float:
        return float(self.lr) if self.lr is not None else DEFAULT_LR[self.optimizer]

    def iterations_for(self, n_frames: int) -> int:
        """Batches to train on a dataset of n_frames: the explicit count, or the epochs rule."""
        if self.iterations is not None:
            return int(self.iterations)
        wanted = math.ceil(self.epochs * n_frames / self.batch_size)
        return int(min(max(wanted, self.min_iterations), self.max_iterations))


def _is_int(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)
