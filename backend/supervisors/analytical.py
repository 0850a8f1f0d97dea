"""The analytical supervisor: the cheapest tier, a motion planner blind to clutter (paper §V-A).

It finds the yellow goal in the frame by template matching (OpenCV normalised cross-correlation,
TM_CCORR_NORMED), converts the match to table coordinates with the camera model, and turns the
arm's known pose into a bounded step toward a grasp: rotate the base to point at the goal, extend
until the goal sits between the fingers, keep the gripper open, leave the turntable still. It
never looks at the clutter, so whatever stands in the way gets pushed (or pushes the goal).

Matching runs on one binarised channel, the "is it yellow" mask (every RGB channel binarised at
limits.BINARY_THRESHOLD: red and green on, blue off), which is about five times faster than
matching the RGB frame and cannot be fooled by the red clutter or the grey arm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from backend.sim import camera, limits, robot
from backend.sim.scenes import GOAL_RADIUS_RANGE
from backend.supervisors.base import Observation, check_cost_per_demo
from backend.supervisors.tiers import COST_PER_DEMO

_LO = limits.BINARY_THRESHOLD + 1  # a channel is "on" above the threshold
_YELLOW_LOW = (_LO, _LO, 0)
_YELLOW_HIGH = (255, 255, limits.BINARY_THRESHOLD)
# The mask is matched against a disc of the middle goal radius (goal radii vary by ±17%); the
# match is then refined to the centroid of the goal's pixels around it (see locate_goal).
TEMPLATE_RADIUS_M: float = 0.5 * sum(GOAL_RADIUS_RANGE)
# Below this correlation (or with fewer yellow pixels) the goal is taken as not visible.
MIN_SCORE: float = 0.5
MIN_PIXELS: int = 12


def goal_mask(frame: np.ndarray) -> np.ndarray:
    """The binarised 'yellow' channel of an RGB frame: 255 where the goal is, 0 elsewhere."""
    return cv2.inRange(frame, _YELLOW_LOW, _YELLOW_HIGH)


def _disc_template(radius_m: float) -> np.ndarray:
    r = radius_m / camera.METRES_PER_PIXEL
    k = int(math.ceil(r)) + 1
    yy, xx = np.mgrid[-k : k + 1, -k : k + 1]
    return np.where(xx * xx + yy * yy <= r * r, 255, 0).astype(np.uint8)


_TEMPLATE = _disc_template(TEMPLATE_RADIUS_M)
_TEMPLATE_HALF = (_TEMPLATE.shape[0] - 1) // 2
_REFINE_HALF = int(math.ceil(GOAL_RADIUS_RANGE[1] / camera.METRES_PER_PIXEL)) + 2


def locate_goal(frame: np.ndarray) -> np.ndarray | None:
    """The goal's centre in table coordinates (metres) found in the frame, or None if not seen."""
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(
            f"frame must be an (H, W, 3) uint8 RGB image, got {frame.shape} {frame.dtype}"
        )
    mask = goal_mask(frame)
    if cv2.countNonZero(mask) < MIN_PIXELS:
        return None
    # Match only where yellow is (plus a template's margin): the same peak as over the whole
    # frame, several times faster. Stray yellow pixels (camera noise) just widen the window.
    x, y, w, h = cv2.boundingRect(mask)
    pad = _TEMPLATE.shape[0]
    x0, y0 = max(x - pad, 0), max(y - pad, 0)
    x1, y1 = min(x + w + pad, mask.shape[1]), min(y + h + pad, mask.shape[0])
    scores = cv2.matchTemplate(mask[y0:y1, x0:x1], _TEMPLATE, cv2.TM_CCORR_NORMED)
    _, best, _, (u, v) = cv2.minMaxLoc(scores)
    if best < MIN_SCORE:
        return None
    # A binary disc template has a flat-topped response when the goal is larger than it (any
    # placement fully inside the disc scores 1), so refine the peak to the centroid of the
    # yellow pixels within one largest-goal radius of it: exact for a whole disc.
    cu, cv = x0 + u + _TEMPLATE_HALF, y0 + v + _TEMPLATE_HALF
    k = _REFINE_HALF
    wx0, wy0 = max(cu - k, 0), max(cv - k, 0)
    window = mask[wy0 : cv + k + 1, wx0 : cu + k + 1]
    m = cv2.moments(window, binaryImage=True)
    if m["m00"] == 0:  # cannot happen with best >= MIN_SCORE, but never divide by zero
        return None
    pixel = np.array([wx0 + m["m10"] / m["m00"], wy0 + m["m01"] / m["m00"]], dtype=np.float64)
    return camera.pixel_to_world(pixel)


def grasp_pose(goal_xy: np.ndarray, depth: float) -> tuple[float, float]:
    """Rotation and extension that put the goal `depth` metres in front of the palm, on the axis."""
    rel = np.asarray(goal_xy, dtype=np.float64) - np.asarray(limits.ARM_BASE)
    rotation = math.atan2(-rel[0], rel[1])  # rotation 0 points along +y, CCW positive
    extension = float(np.hypot(rel[0], rel[1])) - depth
    return rotation, extension


@dataclass
class AnalyticalSupervisor:
    """Template-matching motion planner; implements backend.supervisors.base.Supervisor.

    depth: where the goal's centre should end up, measured from the palm's front face along the
      fingers. It must exceed the largest goal radius (else the palm pushes the goal) and stay
      short of robot.FINGER_LENGTH (else the goal is not between the fingers).
    align_tolerance: the arm extends only once it points within this angle (rad) of the goal,
      so it does not sweep the goal sideways with the fingers on the way in.
    """

    tier: ClassVar[str] = "analytical"
    cost_per_demo: float = COST_PER_DEMO["analytical"]
    depth: float = 0.043
    align_tolerance: float = math.radians(4.0)

    def __post_init__(self) -> None:
        if not 0.0 < self.depth < robot.FINGER_LENGTH:
            raise ValueError(
                f"depth must be in (0, {robot.FINGER_LENGTH}) m (the fingers' length), "
                f"got {self.depth}"
            )
        if not self.align_tolerance > 0:
            raise ValueError(f"align_tolerance must be positive, got {self.align_tolerance}")
        check_cost_per_demo(self.cost_per_demo)

    def control(self, obs: Observation) -> np.ndarray:
        state = np.asarray(obs.state, dtype=np.float64)
        if state.shape != (4,) or not np.all(np.isfinite(state)):
            raise ValueError(f"state must be 4 finite numbers, got {obs.state!r}")
        goal = locate_goal(obs.frame)
        # gripper open, turntable still, whatever else happens
        control = np.array([0.0, 0.0, float(limits.STEP_BOUNDS[2]), 0.0])
        if goal is None:
            return limits.clip_control(control)
        rotation, extension = grasp_pose(goal, self.depth)
        lo, hi = limits.JOINT_LIMITS[0]
        rotation = float(np.clip(rotation, lo, hi))
        lo, hi = limits.JOINT_LIMITS[1]
        extension = float(np.clip(extension, lo, hi))
        d_rotation = rotation - state[0]
        d_extension = extension - state[1]
        if abs(d_rotation) > self.align_tolerance and d_extension > 0:
            d_extension = 0.0  # line up before reaching in
        control[0], control[1] = d_rotation, d_extension
        return limits.clip_control(control)
