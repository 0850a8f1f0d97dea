"""The top-down camera image: OpenCV drawing straight into a fresh 250x250x3 uint8 RGB array.

Colours are chosen so that, after binarising each channel at limits.BINARY_THRESHOLD (what the
policy and the analytical supervisor see), every kind of thing keeps its own binary code:

    background 000, table 001, wall 111, clutter 100 (red), goal 110 (yellow),
    arm shaft and base 010 (green), gripper (palm and fingers) 011 (cyan),
    turntable mark 101 (magenta)

The turntable mark (robot.table_mark_polygon) is the only drawing that shows the table's angle;
it is drawn under the objects, which the table carries along with it. Its code is the one left
free, and its green channel is off, so the analytical tier's "is it yellow" mask never sees it.

Every colour component is at least 45 levels away from the threshold, so mild camera noise and
lighting jitter do not flip the codes of most pixels.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import cv2
import numpy as np

from backend.sim import camera, limits, robot

if TYPE_CHECKING:
    from backend.sim.world import World

Colour = tuple[int, int, int]
BACKGROUND: Colour = (30, 30, 30)
TABLE: Colour = (50, 80, 180)
WALL: Colour = (225, 225, 225)
CLUTTER: Colour = (210, 45, 45)
GOAL: Colour = (240, 210, 40)
SHAFT: Colour = (70, 190, 80)
GRIPPER: Colour = (50, 200, 230)
TABLE_MARK: Colour = (200, 60, 200)

COLOURS: dict[str, Colour] = {
    "background": BACKGROUND,
    "table": TABLE,
    "wall": WALL,
    "clutter": CLUTTER,
    "goal": GOAL,
    "shaft": SHAFT,
    "gripper": GRIPPER,
    "table_mark": TABLE_MARK,
}

_SHIFT = 4  # OpenCV fixed-point bits: sub-pixel vertex positions
_SCALE = float(1 << _SHIFT)
_SIZE = limits.IMAGE_SIZE


def binary_code(colour: Sequence[int]) -> tuple[int, int, int]:
    """A colour's code after binarising each channel at the threshold (as the policy sees it)."""
    return tuple(int(c > limits.BINARY_THRESHOLD) for c in colour)  # type: ignore[return-value]


def _fixed(px: np.ndarray) -> np.ndarray:
    return np.round(px * _SCALE).astype(np.int32)


def _make_background() -> np.ndarray:
    """Everything that never moves: the table, its wall and the arm's base, which sits off the
    table where no object can be drawn over it (the shaft is drawn over it every frame). The
    turntable's mark turns with the table, so it is drawn per frame, not here."""
    img = np.empty((_SIZE, _SIZE, 3), dtype=np.uint8)
    img[:] = BACKGROUND
    c = tuple(_fixed(camera.world_to_pixel(np.zeros(2))).tolist())
    table_r = int(round(limits.TABLE_RADIUS / camera.METRES_PER_PIXEL * _SCALE))
    inner_r = int(round(robot.WALL_INNER_RADIUS / camera.METRES_PER_PIXEL * _SCALE))
    cv2.circle(img, c, table_r, WALL, -1, cv2.LINE_AA, _SHIFT)
    cv2.circle(img, c, inner_r, TABLE, -1, cv2.LINE_AA, _SHIFT)
    cv2.circle(img, _BASE_PX, _BASE_R, SHAFT, -1, cv2.LINE_8, _SHIFT)
    img.setflags(write=False)
    return img


# camera.world_to_pixel, scaled to OpenCV's fixed point: px = (xy - centre) * scale + offset.
_VIEW_CENTRE = np.asarray(camera.VIEW_CENTRE, dtype=np.float64)
_TO_PIXELS = np.array([1.0, -1.0]) * (_SCALE / camera.METRES_PER_PIXEL)
_PIXEL_OFFSET = np.full(2, (limits.IMAGE_SIZE - 1) / 2.0 * _SCALE)
_BASE_PX = tuple(_fixed(camera.world_to_pixel(np.asarray(limits.ARM_BASE))).tolist())
_BASE_R = int(round(robot.BASE_RADIUS / camera.METRES_PER_PIXEL * _SCALE))
_BACKGROUND_IMAGE = _make_background()


def background() -> np.ndarray:
    """A fresh copy of the static scene every frame is drawn over: floor, table, wall, arm base
    (without the turntable's mark, which each frame draws at the table's angle)."""
    return _BACKGROUND_IMAGE.copy()


def render_state(
    state: np.ndarray,
    goal_xy: np.ndarray,
    goal_radius: float,
    clutter_vertices: np.ndarray | None = None,
    part_sizes: Sequence[int] | np.ndarray = (),
    *,
    noise: float = 0.0,
    lighting_jitter: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Draw a scene from plain data: the arm's state (its turntable angle places the table's
    mark), the goal disc and the clutter's polygons.

    clutter_vertices: (V, 2) world points of simple polygons (whole outlines or convex parts),
    one after another; part_sizes: how many vertices each has (see World.clutter_world_outlines
    and World.clutter_world_vertices). Returns a fresh (250, 250, 3) uint8 RGB array. noise and
    lighting_jitter as in `render`.
    """
    if noise < 0 or lighting_jitter < 0:
        raise ValueError(
            f"noise and lighting_jitter must be >= 0, got {noise} and {lighting_jitter}"
        )
    img = _BACKGROUND_IMAGE.copy()
    # One transform to fixed-point pixels for everything: 16 arm corners, the goal, the table
    # mark's 4 corners, the clutter.
    pts = [
        robot.arm_polygons(state).reshape(16, 2),
        np.asarray(goal_xy, dtype=np.float64).reshape(1, 2),
        robot.table_mark_polygon(float(state[3])),
    ]
    if clutter_vertices is not None and len(clutter_vertices):
        pts.append(clutter_vertices)
    px = np.concatenate(pts) - _VIEW_CENTRE
    px *= _TO_PIXELS
    px += _PIXEL_OFFSET
    fixed = np.rint(px).astype(np.int32)

    cv2.fillConvexPoly(img, fixed[17:21], TABLE_MARK, cv2.LINE_8, _SHIFT)
    start = 21
    for k in np.asarray(part_sizes).tolist():  # one call each: overlapping objects must not XOR
        cv2.fillPoly(img, [fixed[start : start + k]], CLUTTER, cv2.LINE_8, _SHIFT)
        start += k
    r = int(round(goal_radius / camera.METRES_PER_PIXEL * _SCALE))
    cv2.circle(img, (int(fixed[16, 0]), int(fixed[16, 1])), r, GOAL, -1, cv2.LINE_8, _SHIFT)
    cv2.fillConvexPoly(img, fixed[0:4], SHAFT, cv2.LINE_8, _SHIFT)
    cv2.fillConvexPoly(img, fixed[4:8], GRIPPER, cv2.LINE_8, _SHIFT)
    cv2.fillConvexPoly(img, fixed[8:12], GRIPPER, cv2.LINE_8, _SHIFT)
    cv2.fillConvexPoly(img, fixed[12:16], GRIPPER, cv2.LINE_8, _SHIFT)

    if noise > 0 or lighting_jitter > 0:
        img = _perturb(img, noise, lighting_jitter, rng or np.random.default_rng())
    return img


def _perturb(img: np.ndarray, noise: float, jitter: float, rng: np.random.Generator) -> np.ndarray:
    """Lighting: a per-channel gain in [1 - jitter, 1 + jitter]; camera noise: additive Gaussian
    with standard deviation noise * 255 per pixel and channel."""
    out = img.astype(np.float32)
    if jitter > 0:
        out *= (1.0 + jitter * rng.uniform(-1.0, 1.0, size=3)).astype(np.float32)
    if noise > 0:
        out += rng.normal(0.0, noise * 255.0, size=out.shape).astype(np.float32)
    return np.clip(out, 0, 255, out=out).astype(np.uint8)


def render(
    world: World,
    *,
    noise: float = 0.0,
    lighting_jitter: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """The camera's view of a world: a fresh (250, 250, 3) uint8 RGB array.

    noise: standard deviation of per-pixel Gaussian noise as a fraction of 255 (0 = none).
    lighting_jitter: per-channel gain drawn from [1 - j, 1 + j] (0 = none).
    rng: the generator for both; pass one for reproducible images (default: a fresh one).
    """
    verts, sizes = world.clutter_world_outlines()
    return render_state(
        world.state,
        world.goal_position(),
        world.goal_radius,
        verts,
        sizes,
        noise=noise,
        lighting_jitter=lighting_jitter,
        rng=rng,
    )
