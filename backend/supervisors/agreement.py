"""How far apart two controls are, and how often two supervisors disagree (the paper's X_{m,m+1}).

The distance is defined once, here, in normalised units (limits.normalise_control: every component
divided by its per-step bound, so each lies in [-1, 1]):

    d(u, v) = mean_i (n(u)_i - n(v)_i) ** 2        over the compared components i

It is the per-label value of the squared-L2 surrogate loss on the policy's [-1, 1] scale (averaged
over components rather than summed, so the threshold does not depend on how many components are
compared). Two controls *agree* when d(u, v) <= epsilon_tilde; DESIGN.md §3 sets
epsilon_tilde = 0.01, i.e. a root-mean-square difference of 10% of the step bound.

By default all four components [rotation, extension, gripper, turntable] are compared. People
correct rotation, extension and the turntable on the labelling page (DESIGN.md §3, "What a tier
can correct"); the gripper stays as the policy's own control. So do the simulated people
(sim_crowd, sim_expert: their `corrects`). Comparisons involving them can pass
components=HUMAN_COMPONENTS.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from backend.sim.limits import CONTROL_NAMES, normalise_control

EPSILON_TILDE: float = 0.01  # DESIGN.md §3: agreement threshold for transfer_agree and X_{m,m+1}
ALL_COMPONENTS: tuple[int, ...] = (0, 1, 2, 3)
# rotation, extension, turntable: what the labelling page lets people (and simulated people)
# correct; the gripper component of their labels is the policy's own control.
HUMAN_COMPONENTS: tuple[int, ...] = (0, 1, 3)


def _as_controls(controls: np.ndarray | Sequence, name: str) -> np.ndarray:
    array = np.asarray(controls, dtype=np.float64)
    if array.ndim == 1:
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != len(CONTROL_NAMES):
        raise ValueError(
            f"{name} must be a control of {len(CONTROL_NAMES)} components or an (N, 4) array, "
            f"got shape {np.shape(controls)}"
        )
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return array


def _check_components(components: Sequence[int]) -> list[int]:
    picked = list(components)
    if not picked:
        raise ValueError("components must name at least one control component")
    for c in picked:
        if not isinstance(c, (int, np.integer)) or not 0 <= c < len(CONTROL_NAMES):
            raise ValueError(f"component {c!r} is not an index into {CONTROL_NAMES}")
    return picked


def control_distances(
    a: np.ndarray | Sequence,
    b: np.ndarray | Sequence,
    components: Sequence[int] = ALL_COMPONENTS,
) -> np.ndarray:
    """d(a_k, b_k) for each row k of two (N, 4) arrays of physical controls (see module doc)."""
    ua, ub = _as_controls(a, "a"), _as_controls(b, "b")
    if ua.shape != ub.shape:
        raise ValueError(f"a and b must have the same shape, got {ua.shape} and {ub.shape}")
    picked = _check_components(components)
    diff = normalise_control(ua)[:, picked] - normalise_control(ub)[:, picked]
    return np.mean(diff**2, axis=1)


def control_distance(
    a: np.ndarray | Sequence,
    b: np.ndarray | Sequence,
    components: Sequence[int] = ALL_COMPONENTS,
) -> float:
    """d(a, b) between two physical controls (see module doc)."""
    distances = control_distances(a, b, components)
    if distances.shape[0] != 1:
        raise ValueError("control_distance compares one control with one; use control_distances")
    return float(distances[0])


def agrees(
    a: np.ndarray | Sequence,
    b: np.ndarray | Sequence,
    epsilon_tilde: float = EPSILON_TILDE,
    components: Sequence[int] = ALL_COMPONENTS,
) -> np.ndarray:
    """Boolean per row: do the controls agree within epsilon_tilde?"""
    if not np.isfinite(epsilon_tilde) or epsilon_tilde < 0:
        raise ValueError(f"epsilon_tilde must be a finite number >= 0, got {epsilon_tilde}")
    return control_distances(a, b, components) <= epsilon_tilde


def disagreement(
    a: np.ndarray | Sequence,
    b: np.ndarray | Sequence,
    epsilon_tilde: float = EPSILON_TILDE,
    components: Sequence[int] = ALL_COMPONENTS,
) -> float:
    """X_{m,m+1}: the share of states where two supervisors' controls differ by more than ε̃.

    a[k] and b[k] are the two supervisors' controls for the same state k.
    """
    agreement = agrees(a, b, epsilon_tilde, components)
    if agreement.size == 0:
        raise ValueError("disagreement needs at least one state")
    return float(np.mean(~agreement))
