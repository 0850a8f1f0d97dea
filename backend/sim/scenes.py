"""Scene sampling and the fixed test set.

`sample_scene(rng)` draws an initial configuration (goal disc, clutter count, shapes, sizes and
poses) from a seeded distribution that often puts clutter in the arm's way, as in the paper's
grasping-in-clutter task. `TEST_SET` is 20 frozen configurations built only from held-out shapes
(backend/sim/test_set.json, written by `generate_test_set()`), most of them with clutter standing
in the corridor the arm would sweep on its straight way to the goal.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from backend.sim import limits, robot
from backend.sim.config import PlacedObject, SceneConfig
from backend.sim.geometry import (
    closer_than,
    convex_distance,
    edge_normals,
    point_polygon_distance,
)
from backend.sim.shapes import get_shape, placed_parts, shape_set

# Everything starts this far inside the table's rim: the wall is inscribed at the edge and has a
# thickness (robot.WALL_THICKNESS), and an object touching it would be wedged from the first step.
TABLE_MARGIN: float = robot.WALL_THICKNESS + 0.005
GOAL_RADIUS_RANGE: tuple[float, float] = (0.025, 0.035)
SCALE_RANGE: tuple[float, float] = (0.75, 1.25)  # 7.5-12.5 cm across
MIN_GAP: float = 0.004  # clearance between any two objects at the start, metres
# The goal lies within this radius of the table's centre, so the fingers fit round it short of
# the wall, and not too near the arm's side, so there is room for clutter in between.
GOAL_REGION_RADIUS: float = 0.21
GOAL_MIN_Y: float = -0.10
# Half-width of the corridor the open fingers sweep from the arm's start to the goal.
CORRIDOR_HALF_WIDTH: float = 0.5 * float(limits.INITIAL_STATE[2]) + robot.FINGER_WIDTH
# Chance that a clutter object is placed in the corridor rather than anywhere on the table
# (training scenes; the test set puts more in the way).
P_IN_CORRIDOR: float = 0.45
TEST_P_IN_CORRIDOR: float = 0.7
TRAINING_CLUTTER: tuple[int, int] = (1, 8)  # training scenes like the test set's: all cluttered
MAX_TRIES_PER_OBJECT: int = 400

TEST_SET_PATH = Path(__file__).with_name("test_set.json")
VALIDATION_SET_PATH = Path(__file__).with_name("validation_set.json")
TEST_SET_SIZE = 20


def arm_start_position() -> np.ndarray:
    """Where the palm's front face is at limits.INITIAL_STATE."""
    return robot.arm_geometry(limits.INITIAL_STATE)["palm_centre"]


def corridor(config: SceneConfig, half_width: float = CORRIDOR_HALF_WIDTH) -> np.ndarray:
    """The rectangle the open gripper sweeps going straight from its start to the goal's centre.

    The analytical supervisor (blind to clutter) drives the palm along the ray from the arm's base
    through the goal, so the swept region is this rectangle, widened by the fingers' opening.
    """
    start = np.asarray(limits.ARM_BASE, dtype=np.float64)
    goal = np.array([config.goal_x, config.goal_y])
    direction = goal - start
    direction /= np.linalg.norm(direction)
    normal = np.array([-direction[1], direction[0]])
    # begin where the palm starts (projected onto the ray), end at the goal's centre
    s0 = float((arm_start_position() - start) @ direction)
    p0 = start + s0 * direction
    return np.array(
        [
            p0 - half_width * normal,
            goal - half_width * normal,
            goal + half_width * normal,
            p0 + half_width * normal,
        ]
    )


def blocking_objects(config: SceneConfig, half_width: float = CORRIDOR_HALF_WIDTH) -> list[int]:
    """Indices of the clutter objects with a part inside `corridor(config)`."""
    lane = corridor(config, half_width)
    return [
        i
        for i, o in enumerate(config.clutter)
        if any(
            convex_distance(part, lane) == 0.0
            for part in placed_parts(o.shape, o.scale, o.x, o.y, o.angle)
        )
    ]


def is_blocked(config: SceneConfig, half_width: float = CORRIDOR_HALF_WIDTH) -> bool:
    """True when some clutter stands between the arm and the goal (see `corridor`)."""
    return bool(blocking_objects(config, half_width))


@dataclass(frozen=True)
class _Placed:
    """An object's parts in table coordinates with a bounding circle for cheap rejections."""

    centre: np.ndarray
    radius: float
    parts: list[np.ndarray]

    @cached_property
    def axes(self) -> list[np.ndarray]:
        """Each part's edge normals: computed once, and only for objects that get that far."""
        return [edge_normals(part) for part in self.parts]


def _start_keep_out() -> _Placed:
    """Region round the retracted gripper where no object may start (it would be pinned at once).

    The box bounding the palm and the fingers at limits.INITIAL_STATE, grown by 1 cm.
    """
    g = robot.arm_geometry(limits.INITIAL_STATE)
    corners = np.concatenate([g["palm"], *g["fingers"]])
    lo, hi = corners.min(axis=0) - 0.01, corners.max(axis=0) + 0.01
    box = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    centre = box.mean(axis=0)
    radius = float(np.linalg.norm(box - centre, axis=1).max())
    return _Placed(centre=centre, radius=radius, parts=[box])


def _place(o: PlacedObject) -> _Placed:
    return _Placed(
        centre=np.array([o.x, o.y]),
        radius=o.scale * get_shape(o.shape).radius,
        parts=placed_parts(o.shape, o.scale, o.x, o.y, o.angle),
    )


def _fits(
    obj: _Placed,
    goal: np.ndarray,
    goal_radius: float,
    placed: list[_Placed],
    keep_out: _Placed,
) -> bool:
    """Whether obj lies inside the table, clear of the goal, the arm's start and the others."""
    inner = limits.TABLE_RADIUS - TABLE_MARGIN
    if np.linalg.norm(obj.centre) + obj.radius > inner and any(
        np.max(np.linalg.norm(part, axis=1)) > inner for part in obj.parts
    ):
        return False
    if np.linalg.norm(obj.centre - goal) < obj.radius + goal_radius + MIN_GAP and any(
        point_polygon_distance(goal, part) < goal_radius + MIN_GAP for part in obj.parts
    ):
        return False
    for other in (keep_out, *placed):
        if np.linalg.norm(obj.centre - other.centre) >= obj.radius + other.radius + MIN_GAP:
            continue
        if any(
            closer_than(p, q, MIN_GAP, ap, aq)
            for p, ap in zip(obj.parts, obj.axes, strict=True)
            for q, aq in zip(other.parts, other.axes, strict=True)
        ):
            return False
    return True


# --- sampling ----------------------------------------------------------------------------------


def _check_clutter(clutter: tuple[int, int]) -> tuple[int, int]:
    try:
        lo, hi = clutter
    except (TypeError, ValueError):
        raise ValueError(f"clutter must be a pair (lo, hi) of integers, got {clutter!r}") from None
    if not all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in (lo, hi)):
        raise ValueError(f"clutter must be a pair (lo, hi) of integers, got {clutter!r}")
    if lo < 0 or hi < 0:
        raise ValueError(f"clutter counts must be non-negative, got ({lo}, {hi})")
    if hi < lo:
        raise ValueError(f"clutter range has hi < lo: ({lo}, {hi})")
    return int(lo), int(hi)


def sample_goal(rng: np.random.Generator) -> tuple[float, float, float]:
    """Goal centre and radius: uniform over the goal region (a disc cut by y >= GOAL_MIN_Y)."""
    radius = float(rng.uniform(*GOAL_RADIUS_RANGE))
    while True:
        x, y = rng.uniform(-GOAL_REGION_RADIUS, GOAL_REGION_RADIUS, size=2)
        if x * x + y * y <= GOAL_REGION_RADIUS**2 and y >= GOAL_MIN_Y:
            return float(x), float(y), radius


def sample_scene(
    rng: np.random.Generator,
    *,
    clutter: tuple[int, int] = (0, 8),
    shapes: str = "train",
    name: str = "",
    p_in_corridor: float = P_IN_CORRIDOR,
) -> SceneConfig:
    """An initial configuration drawn from `rng`; the same generator state gives the same scene.

    The number of clutter objects is uniform in [lo, hi]; each is a shape from the set `shapes`
    ('train', 'test' or 'all') with a random scale and pose, placed inside the table without
    touching the goal, the retracted arm or another object. A fraction p_in_corridor of them is
    placed in the corridor between the arm and the goal, so the direct reach is often blocked.
    """
    lo, hi = _check_clutter(clutter)
    names = shape_set(shapes)
    if not 0.0 <= p_in_corridor <= 1.0:
        raise ValueError(f"p_in_corridor must be a probability in [0, 1], got {p_in_corridor}")
    count = int(rng.integers(lo, hi + 1))
    goal_x, goal_y, goal_radius = sample_goal(rng)
    goal = np.array([goal_x, goal_y])
    probe = SceneConfig(goal_x=goal_x, goal_y=goal_y, goal_radius=goal_radius)
    lane = corridor(probe)
    lane_start, lane_end = 0.5 * (lane[0] + lane[3]), 0.5 * (lane[1] + lane[2])
    lane_dir = lane_end - lane_start
    lane_len = float(np.linalg.norm(lane_dir))
    lane_dir /= lane_len
    lane_normal = np.array([-lane_dir[1], lane_dir[0]])
    keep_out = _start_keep_out()
    inner = limits.TABLE_RADIUS - TABLE_MARGIN

    objects: list[PlacedObject] = []
    placed: list[_Placed] = []
    for k in range(count):
        for _ in range(MAX_TRIES_PER_OBJECT):
            shape = names[int(rng.integers(len(names)))]
            scale = float(rng.uniform(*SCALE_RANGE))
            angle = float(rng.uniform(-math.pi, math.pi))
            if rng.random() < p_in_corridor:
                # somewhere along the lane, short of the goal, with a small sideways offset
                s = rng.uniform(0.15, 1.0) * lane_len - goal_radius - 0.04 * scale
                offset = rng.normal(0.0, 0.5 * CORRIDOR_HALF_WIDTH)
                x, y = lane_start + s * lane_dir + offset * lane_normal
            else:
                rho = inner * math.sqrt(rng.random())
                phi = rng.uniform(-math.pi, math.pi)
                x, y = rho * math.cos(phi), rho * math.sin(phi)
            candidate = PlacedObject(shape=shape, scale=scale, x=float(x), y=float(y), angle=angle)
            obj = _place(candidate)
            if _fits(obj, goal, goal_radius, placed, keep_out):
                objects.append(candidate)
                placed.append(obj)
                break
        else:
            raise ValueError(
                f"could not place clutter object {k + 1} of {count} without overlap after "
                f"{MAX_TRIES_PER_OBJECT} tries; ask for fewer objects"
            )
    return SceneConfig(
        goal_x=goal_x, goal_y=goal_y, goal_radius=goal_radius, clutter=tuple(objects), name=name
    )


def validate_scene(config: SceneConfig) -> None:
    """Raise ValueError unless the configuration is a valid start (shapes, overlaps, table)."""
    lo, hi = GOAL_RADIUS_RANGE
    if not lo <= config.goal_radius <= hi:
        raise ValueError(f"goal radius {config.goal_radius} outside [{lo}, {hi}]")
    inner = limits.TABLE_RADIUS - TABLE_MARGIN
    goal = np.array([config.goal_x, config.goal_y])
    if np.linalg.norm(goal) + config.goal_radius > inner:
        raise ValueError(f"goal at ({config.goal_x:.3f}, {config.goal_y:.3f}) is off the table")
    keep_out = _start_keep_out()
    placed: list[_Placed] = []
    for i, o in enumerate(config.clutter):
        get_shape(o.shape)
        if not o.scale > 0:
            raise ValueError(f"clutter object {i} has non-positive scale {o.scale}")
        obj = _place(o)
        if not _fits(obj, goal, config.goal_radius, placed, keep_out):
            raise ValueError(
                f"clutter object {i} ({o.shape}) leaves the table or overlaps the goal, the arm "
                "or another object"
            )
        placed.append(obj)


# --- the test set ------------------------------------------------------------------------------


def generate_test_set(seed: int = 20160821) -> tuple[SceneConfig, ...]:
    """Build the 20 test configurations (how test_set.json was made).

    Only held-out shapes; object counts cycle through 1-8; the first 16 are redrawn until clutter
    blocks the corridor, the last 4 until it leaves the way open (the clutter then stands
    beside the corridor or behind the goal), so the set also measures reaching among clutter.
    """
    return _generate_set(seed, shapes="test", prefix="test")


def generate_validation_set(seed: int = 20161202) -> tuple[SceneConfig, ...]:
    """The 20 validation configurations: the test set's recipe, from training shapes only.

    Settings (architectures, learning rates, DAgger defaults) are chosen on these, never on the
    test set, whose shapes no training run has seen.
    """
    return _generate_set(seed, shapes="train", prefix="val")


def _generate_set(seed: int, *, shapes: str, prefix: str) -> tuple[SceneConfig, ...]:
    rng = np.random.default_rng(seed)
    configs = []
    for i in range(TEST_SET_SIZE):
        n = 1 + (i * 3) % 8  # 1, 4, 7, 2, 5, 8, 3, 6, ... covers 1-8 evenly
        want_blocked = i < 16
        while True:
            c = sample_scene(rng, clutter=(n, n), shapes=shapes, p_in_corridor=TEST_P_IN_CORRIDOR)
            if is_blocked(c) == want_blocked:
                break
        tag = "blocked" if is_blocked(c) else "open"
        configs.append(
            SceneConfig(
                goal_x=c.goal_x,
                goal_y=c.goal_y,
                goal_radius=c.goal_radius,
                clutter=c.clutter,
                name=f"{prefix}-{i:02d}-n{n}-{tag}",
            )
        )
    return tuple(configs)


def write_test_set(path: Path = TEST_SET_PATH) -> None:
    data = [c.to_dict() for c in generate_test_set()]
    path.write_text(json.dumps(data, indent=1) + "\n")


def write_validation_set(path: Path = VALIDATION_SET_PATH) -> None:
    data = [c.to_dict() for c in generate_validation_set()]
    path.write_text(json.dumps(data, indent=1) + "\n")


def load_test_set(path: Path = TEST_SET_PATH) -> tuple[SceneConfig, ...]:
    return tuple(SceneConfig.from_dict(d) for d in json.loads(path.read_text()))


# Frozen as data so the sets cannot drift with numpy's random streams or this file's code.
TEST_SET: tuple[SceneConfig, ...] = load_test_set()
VALIDATION_SET: tuple[SceneConfig, ...] = load_test_set(VALIDATION_SET_PATH)


def get_test_config(i: int) -> SceneConfig:
    if not isinstance(i, int | np.integer) or not 0 <= i < len(TEST_SET):
        raise ValueError(f"test configuration index must be in 0..{len(TEST_SET) - 1}, got {i!r}")
    return TEST_SET[int(i)]


if __name__ == "__main__":
    write_test_set()
    write_validation_set()
    print(f"wrote {TEST_SET_PATH} and {VALIDATION_SET_PATH}")
