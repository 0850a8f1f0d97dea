"""The interface every tier implements: a state and a frame in, a bounded physical control out.

A tier may say which control components it corrects (`corrects`, indices into
limits.CONTROL_NAMES; all four when absent). The simulated people correct what the labelling
page lets a person correct (agreement.HUMAN_COMPONENTS, DESIGN.md §3): their label for a frame
of a policy's roll-out takes the policy's own control on the other components (`as_label`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from backend.supervisors.agreement import ALL_COMPONENTS

if TYPE_CHECKING:
    from backend.sim.world import World


@dataclass
class Observation:
    """What a supervisor is shown for one frame.

    state: [rotation, extension, gripper, turntable] (limits.CONTROL_NAMES), float64.
    frame: the 250x250x3 uint8 RGB image.
    world: the physics world at this frame, for supervisors allowed to look at it (the
    simulated crowd sees the obstacles, the simulated expert plans on copies); None otherwise.
    Supervisors must never mutate it: copy it first.
    """

    state: np.ndarray
    frame: np.ndarray
    world: World | None = None


@runtime_checkable
class Supervisor(Protocol):
    tier: str  # one of tiers.TIERS
    cost_per_demo: float  # in the paper's units; defaults from tiers.COST_PER_DEMO

    def control(self, obs: Observation) -> np.ndarray:
        """A physical control [Δθ, Δr, Δg, Δφ] within limits.STEP_BOUNDS."""
        ...


def corrected_components(supervisor: object) -> tuple[int, ...]:
    """The control components a tier corrects: its `corrects`, else all four (a program's)."""
    return tuple(getattr(supervisor, "corrects", ALL_COMPONENTS))


def as_label(supervisor: object, control: np.ndarray, policy_control: np.ndarray) -> np.ndarray:
    """A tier's label for a frame where the policy's own control was `policy_control`: the
    tier's control on the components it corrects, the policy's on the others."""
    label = np.array(policy_control, dtype=np.float64)
    picked = list(corrected_components(supervisor))
    label[picked] = np.asarray(control, dtype=np.float64)[picked]
    return label


def checked_seed(seed: object) -> int:
    """A simulated tier's seed: a non-negative int (ValueError otherwise)."""
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    return int(seed)


def check_cost_per_demo(cost_per_demo: float) -> None:
    if not cost_per_demo >= 0:  # NaN too
        raise ValueError(f"cost_per_demo must be non-negative, got {cost_per_demo}")
