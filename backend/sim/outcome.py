"""The episode's outcome, 0/1/2 as in the paper, judged geometrically from the gripper's pose.

0: the gripper (palm and fingers) does not touch the goal disc;
1: it touches the goal but does not enclose it;
2: the goal is enclosed between the fingers: its centre lies in the region bounded by the palm's
   front face, the finger tips and the fingers' inner faces, the disc fits the opening, and no
   clutter shares that region with it (a grasp with clutter between the fingers cannot close on
   the goal, so it counts as a touch; otherwise a kinematic arm that ploughs everything ahead of
   it into the wall would score as well with clutter as without).
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import IntEnum

import numpy as np

from backend.sim import robot
from backend.sim.geometry import convex_distance


class Outcome(IntEnum):
    """An episode's score out of 2, as in the paper (stored and sent as the number)."""

    NO_TOUCH = 0
    TOUCH = 1
    ENCLOSED = 2


# Contacts in the physics settle a little apart or a little into each other: allow that much.
TOUCH_TOLERANCE: float = 0.003  # metres
# A disc gripped tight is squeezed into the fingers by up to this much in total.
GRIP_TOLERANCE: float = 0.006  # metres


def _box_distance(s: float, u: float, s_lo: float, s_hi: float, u_lo: float, u_hi: float):
    """Distance from (s, u) to the axis-aligned box [s_lo, s_hi] x [u_lo, u_hi] (0 inside)."""
    ds = max(s_lo - s, 0.0, s - s_hi)
    du = max(u_lo - u, 0.0, u - u_hi)
    return float(np.hypot(ds, du))


def gripper_distance(goal_xy: np.ndarray, state: np.ndarray) -> float:
    """Distance from a point to the gripper's palm and fingers (0 when inside one of them)."""
    s, u, gap = _gripper_frame(goal_xy, state)
    half = gap / 2.0
    w, length = robot.FINGER_WIDTH, robot.FINGER_LENGTH
    return min(
        _box_distance(s, u, -robot.PALM_DEPTH, 0.0, -robot.PALM_WIDTH / 2, robot.PALM_WIDTH / 2),
        _box_distance(s, u, 0.0, length, half, half + w),
        _box_distance(s, u, 0.0, length, -half - w, -half),
    )


def _gripper_frame(goal_xy: np.ndarray, state: np.ndarray) -> tuple[float, float, float]:
    """The point in the gripper's frame: (along the arm from the palm face, to the left), gap."""
    p, d, n = robot.arm_frame(state)
    gx, gy = (float(v) for v in np.asarray(goal_xy, dtype=np.float64).reshape(2))
    rx, ry = gx - p[0], gy - p[1]
    return rx * d[0] + ry * d[1], rx * n[0] + ry * n[1], float(state[2])


def is_enclosed(goal_xy: np.ndarray, goal_radius: float, state: np.ndarray) -> bool:
    """The goal's centre is between the fingers and the disc fits the opening."""
    s, u, gap = _gripper_frame(goal_xy, state)
    return (
        0.0 <= s <= robot.FINGER_LENGTH
        and abs(u) <= gap / 2.0
        and 2.0 * goal_radius <= gap + GRIP_TOLERANCE
    )


def grasp_region(state: np.ndarray, inset: float = TOUCH_TOLERANCE) -> np.ndarray:
    """The space between the fingers, palm face to tips, as a world polygon (4, 2), shrunk by
    `inset` on every side so that clutter merely resting against the fingers does not count."""
    p, d, n = robot.arm_frame(state)
    s0, s1 = inset, robot.FINGER_LENGTH - inset
    u = max(float(state[2]) / 2.0 - inset, 0.0)
    corners = [(s0, -u), (s1, -u), (s1, u), (s0, u)]
    return np.array([p + s * d + v * n for s, v in corners])


def clutter_in_grasp(state: np.ndarray, clutter_parts: Sequence[np.ndarray]) -> bool:
    """Whether any convex clutter part reaches into the space between the fingers."""
    if not len(clutter_parts):
        return False
    region = grasp_region(state)
    return any(convex_distance(part, region) == 0.0 for part in clutter_parts)


def outcome(
    goal_xy: np.ndarray,
    goal_radius: float,
    state: np.ndarray,
    clutter_parts: Sequence[np.ndarray] = (),
) -> Outcome:
    """0 = gripper does not touch the goal, 1 = touches but does not enclose it (or clutter is
    caught between the fingers with it), 2 = enclosed. clutter_parts: world-frame convex parts."""
    if goal_radius <= 0 or not np.isfinite(goal_radius):
        raise ValueError(f"goal_radius must be positive and finite, got {goal_radius}")
    state = np.asarray(state, dtype=np.float64)
    if state.shape != (4,):
        raise ValueError(f"state must have shape (4,), got {state.shape}")
    if is_enclosed(goal_xy, goal_radius, state):
        return Outcome.TOUCH if clutter_in_grasp(state, clutter_parts) else Outcome.ENCLOSED
    if gripper_distance(goal_xy, state) <= goal_radius + TOUCH_TOLERANCE:
        return Outcome.TOUCH
    return Outcome.NO_TOUCH
