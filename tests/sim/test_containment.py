"""Objects never leave the table: a property test over many scenes and random, hostile controls.

A kinematic arm can push a body through a wall in pymunk; the world prevents it (thick wall,
travel-bounded substeps, and putting squeezed bodies back inside). This checks the promise from
outside: after every control step, every vertex of every clutter object and the whole goal disc
lie inside the wall's inner face (within the containment tolerance), so on the table.
"""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from backend.sim import limits, robot
from backend.sim.config import PlacedObject, SceneConfig
from backend.sim.scenes import sample_scene
from backend.sim.world import CONTAINMENT_TOLERANCE, MAX_BODY_SPEED, World

INSIDE = robot.WALL_INNER_RADIUS + CONTAINMENT_TOLERANCE + 1e-9


def _max_radius(world: World) -> float:
    verts, _ = world.clutter_world_vertices()
    goal = float(np.linalg.norm(world.goal_position())) + world.goal_radius
    return max(goal, float(np.max(np.linalg.norm(verts, axis=1)))) if len(verts) else goal


def _controls(style: str, rng: np.random.Generator, n: int) -> np.ndarray:
    """Normalised actions (n, 4) in one of several hostile styles."""
    if style == "uniform":
        a = rng.uniform(-1, 1, size=(n, 4))
    elif style == "bang_bang":  # always at the step bounds: the fastest sweeps there are
        a = rng.choice([-1.0, 1.0], size=(n, 4))
    else:  # "reach_and_sweep": extend far, then sweep side to side, table turning
        a = np.empty((n, 4))
        a[:, 0] = np.sign(np.sin(np.arange(n) / rng.uniform(2, 6)))
        a[:, 1] = rng.uniform(0.3, 1.0, size=n)
        a[:, 2] = rng.uniform(-1, 1, size=n)
        a[:, 3] = rng.choice([-1.0, 1.0]) * rng.uniform(0, 1, size=n)
    return a * limits.STEP_BOUNDS


@settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    scene_seed=st.integers(0, 2**32 - 1),
    action_seed=st.integers(0, 2**32 - 1),
    clutter=st.integers(0, 16),
    style=st.sampled_from(["uniform", "bang_bang", "reach_and_sweep"]),
    substeps=st.sampled_from([None, None, 1, 3]),
)
def test_nothing_leaves_the_table(scene_seed, action_seed, clutter, style, substeps):
    config = sample_scene(
        np.random.default_rng(scene_seed), clutter=(clutter, clutter), shapes="all"
    )
    world = World(config, substeps=substeps)
    for control in _controls(style, np.random.default_rng(action_seed), limits.T):
        world.step(control)
        assert _max_radius(world) <= INSIDE, (world.t, world.snapshot())
        snap = world.snapshot()
        speeds = [np.hypot(*b["velocity"]) for b in [snap["goal"], *snap["clutter"]]]
        assert max(speeds) <= MAX_BODY_SPEED + 1e-9  # nothing is shot off the arm
    assert _max_radius(world) <= limits.TABLE_RADIUS


def test_without_the_containment_step_these_controls_do_push_objects_off(monkeypatch):
    """The property above has teeth: pymunk alone lets the kinematic arm force bodies out."""
    monkeypatch.setattr(World, "_contain", lambda self: None)
    config = sample_scene(np.random.default_rng(33), clutter=(8, 8), shapes="all")
    world = World(config)
    worst = 0.0
    for control in _controls("reach_and_sweep", np.random.default_rng(34), limits.T):
        world.step(control)
        worst = max(worst, _max_radius(world))
    assert worst > limits.TABLE_RADIUS


def test_an_object_squeezed_against_the_wall_stays_inside():
    # A bar lying by the far wall, the arm driven straight through it and on past the wall.
    bar = PlacedObject("bar", 1.0, 0.0, robot.WALL_INNER_RADIUS - 0.02, 0.0)
    world = World(SceneConfig(goal_x=-0.15, goal_y=0.0, goal_radius=0.03, clutter=(bar,)))
    for _ in range(limits.T):
        world.step(np.array([0.0, limits.STEP_BOUNDS[1], 0.0, 0.0]))
        assert _max_radius(world) <= INSIDE
    assert world.state[1] == limits.JOINT_LIMITS[1, 1]  # the arm did reach past the wall
