"""The world's shortcuts give the answers of the slow, plain computations they stand in for."""

import numpy as np
import pytest

from backend.sim import robot
from backend.sim.config import PlacedObject, SceneConfig
from backend.sim.outcome import outcome as judge_outcome
from backend.sim.world import World


@pytest.mark.parametrize(
    "controls",
    [
        [],  # at home: rotation 0, retracted outside the wall
        [[0.2, 0.01, -0.004, 0.0]] * 3,
        [[-0.25, 0.01, 0.003, 0.0]] * 4,
    ],
)
def test_the_outcome_is_the_judges_for_goals_all_around_the_gripper(controls):
    # World.outcome skips the judge when the goal is clearly out of the gripper's reach; the
    # answer must be the judge's wherever the goal is, in particular just past that clearance.
    config = SceneConfig(
        goal_x=0.15,
        goal_y=0.15,
        goal_radius=0.03,
        clutter=(PlacedObject("square", 0.4, -0.18, 0.1, 0.3),),
    )
    world = World(config)
    for c in controls:
        world.step(np.array(c))
    snapshot = world.snapshot()
    centre, direction, lateral = robot.arm_frame(world.state)
    seen = set()
    for along in np.linspace(-0.12, 0.18, 31):
        for side in np.linspace(-0.16, 0.16, 33):
            goal = centre + along * direction + side * lateral
            snapshot["goal"]["position"] = goal.tolist()
            w = World.from_snapshot(snapshot)
            clutter = w.clutter_polygons()
            expected = judge_outcome(w.goal_position(), w.goal_radius, w.state, clutter)
            assert w.outcome() == expected, (along, side)
            seen.add(expected)
    assert seen == {0, 1, 2}


def test_pymunks_public_api_gives_the_private_paths_episode_to_the_bit(monkeypatch):
    # The hot loop calls chipmunk's C API only on the pymunk versions it was checked on; any
    # other version takes pymunk's public attributes, which must simulate the same world.
    from backend.sim import world as world_module
    from backend.sim.scenes import load_test_set

    rng = np.random.default_rng(7)
    controls = rng.uniform(-1.0, 1.0, size=(12, 4)) * np.array([0.2, 0.02, 0.01, 0.2])

    def episode() -> list:
        worlds = [World(config) for config in load_test_set()[:4]]
        for world in worlds:
            for c in controls:
                world.step(c)
        return [w.snapshot() for w in worlds]

    private = episode()
    monkeypatch.setattr(world_module, "_cp", world_module._PUBLIC_CHIPMUNK)
    assert episode() == private
