"""The robot's geometry: the arm's dimensions and parts, and the turntable it works over (its
wall and its mark), as pure functions of the 4-state [rotation, extension, gripper, turntable].

World frame: metres, origin at the table's centre, x to the right, y away from the arm's base
(the base sits at limits.ARM_BASE, below the table). The physics (world.py), the outcome, the
renderer, the scenes and the supervisors build on these; camera.geometry_description exports
them for the labelling page, which re-implements `arm_geometry` without retyping constants.
"""

from __future__ import annotations

import math

import numpy as np

from backend.sim import limits

# --- dimensions (metres) --------------------------------------------------------------------------

WALL_THICKNESS: float = 0.015  # the drawn ring; the table's edge is its outer side
WALL_INNER_RADIUS: float = limits.TABLE_RADIUS - WALL_THICKNESS  # objects stay inside this
FINGER_LENGTH: float = 0.06  # from the palm's front face to the finger tips
FINGER_WIDTH: float = 0.012
PALM_DEPTH: float = 0.02  # the palm extends this far behind its front face
# The palm is a rail the fingers slide along: wide enough for the largest opening.
PALM_WIDTH: float = float(limits.JOINT_LIMITS[2, 1]) + 2.0 * FINGER_WIDTH
SHAFT_WIDTH: float = 0.016
BASE_RADIUS: float = 0.025  # drawn only

# The turntable's mark: a radial bar painted on the table that turns with it, so its angle is
# visible in the frame (the simulated tiers' table labels depend on it). At turntable angle φ it
# points from the centre at world angle φ (CCW from +x). It lies in the outer part of the table,
# clear of the centre where the goal usually stands, and short of the wall.
TABLE_MARK_INNER: float = 0.16
TABLE_MARK_OUTER: float = WALL_INNER_RADIUS - 0.012
TABLE_MARK_WIDTH: float = 0.012


# --- arm ------------------------------------------------------------------------------------


def arm_direction(rotation: float) -> np.ndarray:
    """Unit vector the arm points along; rotation 0 is +y (at the table's centre), CCW positive."""
    return np.array([-math.sin(rotation), math.cos(rotation)])


def arm_frame(state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(palm_centre, direction, lateral) for a state: the gripper's origin and unit axes."""
    rotation, extension = float(state[0]), float(state[1])
    c, s = math.cos(rotation), math.sin(rotation)
    bx, by = limits.ARM_BASE
    return (
        np.array([bx - extension * s, by + extension * c]),
        np.array([-s, c]),
        np.array([-c, -s]),
    )


def arm_polygons(state: np.ndarray) -> np.ndarray:
    """The arm's rectangles (4, 4, 2) in world coordinates: shaft, palm, left and right finger.

    Each has CCW corners. In the gripper's frame (along the arm from the palm's front face, and
    to the arm's left) they are: shaft [-extension, -PALM_DEPTH] x +-SHAFT_WIDTH/2 (from the
    base to the palm), palm [-PALM_DEPTH, 0] x +-PALM_WIDTH/2, fingers [0, FINGER_LENGTH] x
    [gripper/2, gripper/2 + FINGER_WIDTH] on the left and the mirror image on the right.
    """
    extension, half_gap = float(state[1]), float(state[2]) / 2.0
    p, d, n = arm_frame(state)
    sw, pw, fw = SHAFT_WIDTH / 2.0, PALM_WIDTH / 2.0, FINGER_WIDTH
    boxes = (  # (along lo, along hi, lateral lo, lateral hi)
        (-extension, min(-PALM_DEPTH, -1e-6), -sw, sw),
        (-PALM_DEPTH, 0.0, -pw, pw),
        (0.0, FINGER_LENGTH, half_gap, half_gap + fw),
        (0.0, FINGER_LENGTH, -half_gap - fw, -half_gap),
    )
    along = np.array([(a0, a1, a1, a0) for a0, a1, _, _ in boxes]).reshape(16, 1)
    lateral = np.array([(l0, l0, l1, l1) for _, _, l0, l1 in boxes]).reshape(16, 1)
    return (p + along * d + lateral * n).reshape(4, 4, 2)


def arm_geometry(state: np.ndarray) -> dict[str, np.ndarray]:
    """The arm's parts in world coordinates for a state [rotation, extension, gripper, turntable].

    Keys:
      base (2,): the arm's pivot (limits.ARM_BASE).
      direction (2,): unit vector along the arm; lateral (2,): unit vector to the arm's left.
      palm_centre (2,): centre of the palm's front face, at distance `extension` from the base.
      gripper_centre (2,): centre of the region between the fingers (where the goal should be).
      shaft (4, 2), palm (4, 2): rectangles (CCW corners, see arm_polygons).
      fingers (2, 4, 2): the left and right finger rectangles; their inner faces are `gripper`
        apart and they reach FINGER_LENGTH in front of the palm.
    The turntable angle does not move the arm.
    """
    s = np.asarray(state, dtype=np.float64)
    if s.shape != (4,):
        raise ValueError(f"state must have shape (4,), got {s.shape}")
    p, d, n = arm_frame(s)
    polys = arm_polygons(s)
    return {
        "base": np.asarray(limits.ARM_BASE, dtype=np.float64),
        "direction": d,
        "lateral": n,
        "palm_centre": p,
        "gripper_centre": p + d * (FINGER_LENGTH / 2.0),
        "shaft": polys[0],
        "palm": polys[1],
        "fingers": polys[2:4],
    }


def table_mark_polygon(turntable: float) -> np.ndarray:
    """The turntable mark's rectangle (4, 2) in world coordinates, CCW corners, at angle φ."""
    d = np.array([math.cos(turntable), math.sin(turntable)])
    n = np.array([-d[1], d[0]])
    h = TABLE_MARK_WIDTH / 2.0
    a, b = TABLE_MARK_INNER, TABLE_MARK_OUTER
    return np.array([a * d - h * n, b * d - h * n, b * d + h * n, a * d + h * n])
