"""The physics world: controls and limits, pushing, the turntable, friction, copies, snapshots."""

import json
import math

import numpy as np
import pytest

from backend.sim import limits, robot
from backend.sim.config import PlacedObject, SceneConfig
from backend.sim.outcome import Outcome
from backend.sim.scenes import load_test_set, sample_scene
from backend.sim.shapes import get_shape
from backend.sim.world import World

NOOP = np.zeros(4)
EXTEND = np.array([0.0, 0.01, 0.0, 0.0])


def _scene(*clutter: PlacedObject, goal=(0.15, 0.15), radius=0.03) -> SceneConfig:
    return SceneConfig(goal_x=goal[0], goal_y=goal[1], goal_radius=radius, clutter=clutter)


def test_a_new_world_starts_at_the_initial_state():
    w = World(_scene())
    assert np.array_equal(w.state, limits.INITIAL_STATE)
    assert w.t == 0
    assert np.allclose(w.goal_position(), [0.15, 0.15])
    assert w.goal_radius == 0.03


@pytest.mark.parametrize("phi", [0.0, 1.3, -2.5])
def test_the_physical_arm_is_where_the_drawn_arm_is(phi):
    # The kinematic bodies live in the turntable's frame; turned back by the table's angle they
    # must sit exactly on robot.arm_geometry, which the renderer and the outcome use.
    w = World(_scene())
    w.step(np.array([0.2, 0.01, -0.004, 0.0]))
    w._state = np.array([0.3, 0.45, 0.09, phi])
    w._set_arm_pose(w._state)
    g = robot.arm_geometry(w.state)
    c, s = math.cos(phi), math.sin(phi)
    rot = np.array([[c, -s], [s, c]])
    palm_body, *finger_bodies = w._arm_bodies
    assert np.allclose(rot @ tuple(palm_body.position), g["palm_centre"])
    for body, finger in zip(finger_bodies, g["fingers"], strict=True):
        assert np.allclose(rot @ tuple(body.position), finger.mean(axis=0))
        assert math.isclose(body.angle + phi, 0.3)


def test_controls_are_clipped_to_the_step_bounds_then_to_the_joint_limits():
    w = World(_scene())
    w.step(np.array([1.0, 1.0, -1.0, -1.0]))  # far past every bound
    expected = limits.INITIAL_STATE + np.array([1, 1, -1, -1]) * limits.STEP_BOUNDS
    assert np.allclose(w.state, expected)
    assert w.t == 1
    for _ in range(80):
        w.step(np.array([1.0, 1.0, -1.0, -1.0]))
    lo, hi = limits.JOINT_LIMITS[:, 0], limits.JOINT_LIMITS[:, 1]
    assert np.allclose(w.state, [hi[0], hi[1], lo[2], lo[3]])


@pytest.mark.parametrize(
    ("control", "message"),
    [
        (np.zeros(3), "shape"),
        (np.zeros((2, 2)), "shape"),
        (np.array([0.0, math.nan, 0.0, 0.0]), "extension"),
        (np.array([0.0, 0.0, 0.0, math.inf]), "turntable"),
    ],
)
def test_bad_controls_are_refused_with_a_clear_error(control, message):
    w = World(_scene())
    with pytest.raises(ValueError, match=message):
        w.step(control)
    assert w.t == 0


def test_bad_configs_are_refused():
    with pytest.raises(ValueError, match="unknown shape"):
        World(_scene(PlacedObject("no_such_shape", 1.0, 0.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match="SceneConfig"):
        World({"goal_x": 0.0})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="goal_radius"):
        World(_scene(radius=0.0))


def test_the_palm_pushes_an_object_in_its_way():
    # A square straight ahead of the arm: extending the arm pushes it along +y.
    start = np.array([0.0, -0.12])
    w = World(_scene(PlacedObject("square", 1.0, *start, 0.0), goal=(0.2, 0.1)))
    for _ in range(30):
        w.step(EXTEND)
    ((_, xy, _),) = w.clutter_poses()
    palm_y = robot.arm_geometry(w.state)["palm_centre"][1]
    assert xy[1] > start[1] + 0.05
    assert xy[1] > palm_y  # pushed ahead of the palm, not passed through
    assert abs(xy[0]) < 0.05


def test_the_turntable_carries_the_objects_and_the_goal():
    obj = PlacedObject("bar", 1.0, 0.1, -0.05, 0.3)
    w = World(_scene(obj, goal=(-0.1, 0.12)))
    turn = np.array([0.0, 0.0, 0.0, limits.STEP_BOUNDS[3]])
    for _ in range(4):
        w.step(turn)
    phi = 4 * limits.STEP_BOUNDS[3]
    rot = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    ((_, xy, angle),) = w.clutter_poses()
    assert np.allclose(xy, rot @ [0.1, -0.05], atol=2e-3)
    assert math.isclose(angle, 0.3 + phi, abs_tol=1e-2)
    assert np.allclose(w.goal_position(), rot @ [-0.1, 0.12], atol=2e-3)
    assert math.isclose(w.state[3], phi)


def test_friction_stops_a_pushed_object():
    w = World(_scene(PlacedObject("square", 0.8, 0.0, -0.15, 0.0), goal=(0.2, 0.1)))
    for _ in range(25):
        w.step(EXTEND)
    for _ in range(5):
        w.step(np.array([0.0, -0.01, 0.0, 0.0]))
    before = w.clutter_poses()[0][1]
    for _ in range(3):
        w.step(NOOP)
    after = w.clutter_poses()[0][1]
    assert np.allclose(before, after, atol=1e-6)


def test_the_fingers_can_enclose_the_goal():
    w = World(_scene(goal=(0.0, -0.06)))
    while w.outcome() != Outcome.ENCLOSED and w.t < 40:
        w.step(EXTEND)
    assert w.outcome() == Outcome.ENCLOSED
    # it stays enclosed while the arm carries it on
    for _ in range(5):
        w.step(np.array([limits.STEP_BOUNDS[0] / 5, 0.0, 0.0, 0.0]))
    assert w.outcome() == Outcome.ENCLOSED


def test_clutter_polygons_are_the_shapes_parts_placed_in_the_world():
    obj = PlacedObject("l_shape", 0.9, 0.05, 0.1, 0.7)
    w = World(_scene(obj))
    parts = w.clutter_polygons()
    shape = get_shape("l_shape")
    assert len(parts) == len(shape.parts) > 1
    c, s = math.cos(0.7), math.sin(0.7)
    for world_part, local in zip(parts, shape.parts, strict=True):
        expected = (local * 0.9) @ np.array([[c, s], [-s, c]]) + [0.05, 0.1]
        assert np.allclose(world_part, expected)
    name, xy, angle = w.clutter_poses()[0]
    assert name == "l_shape" and np.allclose(xy, [0.05, 0.1]) and math.isclose(angle, 0.7)


def _run(world: World, actions: np.ndarray) -> np.ndarray:
    for a in actions:
        world.step(a)
    return np.concatenate(
        [world.state, world.goal_position(), *[xy for _, xy, _ in world.clutter_poses()]]
    )


def _actions(seed: int, n: int = 30) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.uniform(-1.0, 1.0, size=(n, 4))
    a[:, 1] = np.abs(a[:, 1])  # reach into the clutter
    return a * limits.STEP_BOUNDS


def test_a_copy_is_independent_and_copies_agree_with_each_other():
    w = World(load_test_set()[7])
    _run(w, _actions(1))
    first, second = w.copy(), w.copy()
    frozen = w.snapshot()
    assert first.snapshot() == frozen
    more = _actions(2)
    end_first = _run(first, more)
    assert w.snapshot() == frozen  # stepping a copy leaves the original alone
    assert np.array_equal(_run(second, more), end_first)  # copies of one world agree exactly
    # The original follows the same physics (its contact cache may be ordered differently, so
    # cluttered contacts can part ways after a while): the arm is kinematic and agrees exactly.
    assert np.array_equal(_run(w, more)[:4], end_first[:4])


def test_a_snapshot_survives_json_and_restores_the_world():
    w = World(load_test_set()[5])
    _run(w, _actions(3))
    data = json.loads(json.dumps(w.snapshot()))
    restored = World.from_snapshot(data)
    assert restored.t == w.t
    assert np.array_equal(restored.state, w.state)
    assert np.allclose(restored.goal_position(), w.goal_position(), rtol=0, atol=1e-12)
    for (n1, p1, a1), (n2, p2, a2) in zip(w.clutter_poses(), restored.clutter_poses(), strict=True):
        assert n1 == n2
        assert np.allclose(p1, p2, rtol=0, atol=1e-12) and math.isclose(a1, a2, abs_tol=1e-12)
    # Without pymunk's contact cache the continuation is the same physics, not the same digits.
    more = _actions(4, n=3)
    assert np.allclose(_run(restored, more), _run(w, more), atol=0.01)


def test_a_malformed_snapshot_is_refused():
    w = World(_scene())
    data = w.snapshot()
    del data["goal"]
    with pytest.raises(ValueError, match="snapshot"):
        World.from_snapshot(data)
    data = w.snapshot()
    data["state"] = [0.0, math.nan, 0.0, 0.0]
    with pytest.raises(ValueError, match="state"):
        World.from_snapshot(data)


def test_the_same_scene_and_controls_give_the_same_episode():
    cfg = sample_scene(np.random.default_rng(11), clutter=(8, 8), shapes="train")
    actions = _actions(5, n=60)
    assert np.array_equal(_run(World(cfg), actions), _run(World(cfg), actions))


def test_fixed_substeps_are_honoured_and_validated():
    w = World(_scene(), substeps=3)
    w.step(EXTEND)
    assert w.substeps == 3
    with pytest.raises(ValueError, match="substeps"):
        World(_scene(), substeps=0)
