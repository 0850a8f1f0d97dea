"""What callers hand the services: validated run settings and frames to store.

RunCreate is backend.learning.spec.RunSpec itself: the POST /runs body, the stored run and the
algorithm's settings are validated there, not here. FrameIn checks a frame's control and state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from backend.learning.spec import RunSpec, Strategy, TierSetting
from backend.sim.limits import CONTROL_NAMES, STEP_BOUNDS
from backend.supervisors.tiers import Tier

# The run specification is the learning loop's own (backend.learning.spec); these names are the
# ones the database and the API use for it.
RunCreate = RunSpec
TierName = Tier
StrategyName = Strategy

__all__ = ["FrameIn", "RunCreate", "StrategyName", "TierName", "TierSetting", "check_control"]


# Plain floats: the check runs for every label of every submission, so keep it cheap.
_BOUNDS: tuple[tuple[int, str, float], ...] = tuple(
    (i, name, float(bound))
    for i, (name, bound) in enumerate(zip(CONTROL_NAMES, STEP_BOUNDS, strict=True))
)
_NUMBER = (int, float, np.floating, np.integer)


def check_control(values: Any) -> list[float]:
    """A label's control as 4 finite floats within limits.STEP_BOUNDS.

    ValueError naming the offending component (index and name) otherwise. (A NaN fails the
    `-bound <= v <= bound` test too, so one comparison per component covers NaN and inf.)
    """
    if isinstance(values, np.ndarray):
        values = values.tolist()
    if not isinstance(values, list | tuple) or len(values) != len(_BOUNDS):
        n = len(values) if isinstance(values, list | tuple) else type(values).__name__
        raise ValueError(
            f"a control has {len(CONTROL_NAMES)} components {list(CONTROL_NAMES)}, got {n}"
        )
    out: list[float] = []
    for (i, name, bound), value in zip(_BOUNDS, values, strict=True):
        if value.__class__ is not float:
            if isinstance(value, bool) or not isinstance(value, _NUMBER):
                raise ValueError(f"component {i} ({name}) is not a number: {value!r}")
            value = float(value)
        if not -bound <= value <= bound:
            if not math.isfinite(value):
                raise ValueError(f"component {i} ({name}) is {value}, not a finite number")
            raise ValueError(
                f"component {i} ({name}) = {value:g} is outside the step bound ±{bound:g}"
            )
        out.append(value)
    return out


def check_vector4(values: Any, what: str) -> list[float]:
    """Any 4 finite floats (a state or a policy control, which need not be within bounds)."""
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (len(CONTROL_NAMES),) or not np.all(np.isfinite(array)):
        raise ValueError(f"{what} must be 4 finite floats {list(CONTROL_NAMES)}, got {values!r}")
    return array.tolist()


@dataclass
class FrameIn:
    """One frame of a roll-out to store: the image, the robot state and the policy's control."""

    image: np.ndarray  # IMAGE_SIZE x IMAGE_SIZE x 3 uint8 RGB
    state: Any  # 4 floats, limits.CONTROL_NAMES order
    policy_control: Any  # 4 floats, physical units
    world_snapshot: dict[str, Any] | None = field(default=None)
