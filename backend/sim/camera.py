"""The fixed top-down camera: world points to pixels and back, and the scene's drawing constants.

World frame: metres, origin at the table's centre, x to the right, y away from the arm's base
(the base sits at limits.ARM_BASE, below the table). Image frame: float pixel coordinates whose
integers are pixel centres, u to the right, v down; the image is limits.IMAGE_SIZE square.

The view is centred so the whole table and the arm's base (near the bottom edge) are visible.
`geometry_description()` exports the camera and the robot's geometry (robot.py) as plain JSON so
the browser can re-implement `robot.arm_geometry` and `world_to_pixel` without retyping constants.
"""

from __future__ import annotations

import numpy as np

from backend.sim import limits
from backend.sim.robot import (
    BASE_RADIUS,
    FINGER_LENGTH,
    FINGER_WIDTH,
    PALM_DEPTH,
    PALM_WIDTH,
    SHAFT_WIDTH,
    TABLE_MARK_INNER,
    TABLE_MARK_OUTER,
    TABLE_MARK_WIDTH,
    WALL_INNER_RADIUS,
)

# --- camera -----------------------------------------------------------------------------------

VIEW_SIZE: float = 0.76  # metres shown across the image (table 0.60 + margins + the base)
METRES_PER_PIXEL: float = VIEW_SIZE / limits.IMAGE_SIZE
# World point at the image's centre: the view spans y in [-0.45, 0.31], x in [-0.38, 0.38].
VIEW_CENTRE: tuple[float, float] = (0.0, -0.07)
_HALF = (limits.IMAGE_SIZE - 1) / 2.0


def world_to_pixel(xy: np.ndarray) -> np.ndarray:
    """World points (..., 2) in metres -> float pixel coordinates (..., 2), (u right, v down)."""
    p = np.asarray(xy, dtype=np.float64)
    out = np.empty(p.shape, dtype=np.float64)
    out[..., 0] = _HALF + (p[..., 0] - VIEW_CENTRE[0]) / METRES_PER_PIXEL
    out[..., 1] = _HALF - (p[..., 1] - VIEW_CENTRE[1]) / METRES_PER_PIXEL
    return out


def pixel_to_world(px: np.ndarray) -> np.ndarray:
    """Float pixel coordinates (..., 2) -> world points (..., 2) in metres; inverse of the above."""
    p = np.asarray(px, dtype=np.float64)
    out = np.empty(p.shape, dtype=np.float64)
    out[..., 0] = VIEW_CENTRE[0] + (p[..., 0] - _HALF) * METRES_PER_PIXEL
    out[..., 1] = VIEW_CENTRE[1] - (p[..., 1] - _HALF) * METRES_PER_PIXEL
    return out


def geometry_description() -> dict:
    """Every constant needed to draw the scene and the arm elsewhere (JSON-serialisable).

    The labelling page re-implements `robot.arm_geometry` and `world_to_pixel` from this.
    """
    return {
        "units": "metres, radians; image pixels with integer pixel centres, u right, v down",
        "image_size": limits.IMAGE_SIZE,
        "camera": {
            "metres_per_pixel": METRES_PER_PIXEL,
            "view_centre": list(VIEW_CENTRE),
            "formula": "u = (size-1)/2 + (x - cx)/mpp; v = (size-1)/2 - (y - cy)/mpp",
        },
        "table_radius": limits.TABLE_RADIUS,
        "wall_inner_radius": WALL_INNER_RADIUS,
        "table_mark": {
            "inner": TABLE_MARK_INNER,
            "outer": TABLE_MARK_OUTER,
            "width": TABLE_MARK_WIDTH,
            "direction": "at turntable angle phi the bar points along (cos(phi), sin(phi))",
        },
        "arm_base": list(limits.ARM_BASE),
        "base_radius": BASE_RADIUS,
        "arm_direction": "rotation 0 points along +y; direction = (-sin(rotation), cos(rotation))",
        "finger_length": FINGER_LENGTH,
        "finger_width": FINGER_WIDTH,
        "palm_depth": PALM_DEPTH,
        "palm_width": PALM_WIDTH,
        "shaft_width": SHAFT_WIDTH,
        "state_names": list(limits.CONTROL_NAMES),
        "joint_limits": limits.JOINT_LIMITS.tolist(),
        "step_bounds": limits.STEP_BOUNDS.tolist(),
    }
