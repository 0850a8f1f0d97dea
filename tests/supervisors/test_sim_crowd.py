"""The simulated crowd: bounded, seeded, human-like, better than the analytical tier in clutter."""

import numpy as np
import pytest

from backend.sim import robot
from backend.sim.config import SceneConfig
from backend.sim.limits import INITIAL_STATE, STEP_BOUNDS
from backend.sim.outcome import Outcome
from backend.sim.render import render
from backend.sim.scenes import TEST_SET
from backend.sim.world import World
from backend.supervisors.agreement import HUMAN_COMPONENTS
from backend.supervisors.analytical import AnalyticalSupervisor
from backend.supervisors.base import Observation, Supervisor
from backend.supervisors.registry import make_supervisor
from backend.supervisors.sim_crowd import (
    DEFAULT_DEPTH,
    DEPTH_TOLERANCE,
    Approach,
    SimCrowdSupervisor,
    approach_control,
    clutter_between_fingers,
)
from backend.supervisors.tiers import COST_PER_DEMO


def test_is_a_supervisor_of_its_tier_with_the_tier_cost():
    crowd = make_supervisor("sim_crowd", seed=3)
    assert isinstance(crowd, Supervisor)
    assert crowd.tier == "sim_crowd"
    assert crowd.cost_per_demo == COST_PER_DEMO["sim_crowd"]


def test_controls_stay_within_step_bounds_even_when_very_noisy(drive):
    noisy = SimCrowdSupervisor(seed=5, motor_noise=3.0, p_lapse=0.5, lag=0.9)
    _, controls = drive(noisy, TEST_SET[5], 40)
    assert np.all(np.abs(controls) <= STEP_BOUNDS)
    assert np.all(np.isfinite(controls))


def test_holds_the_gripper_as_a_person_on_the_page_does(drive):
    # the page lets a person correct rotation, extension and the turntable, not the gripper
    assert SimCrowdSupervisor.corrects == HUMAN_COMPONENTS
    world, controls = drive(SimCrowdSupervisor(seed=2), TEST_SET[5], 40)
    assert np.all(controls[:, 2] == 0.0)
    assert world.state[2] == INITIAL_STATE[2]
    assert np.any(controls[:, 3] != 0) or np.any(controls[:, 0] != 0)


def test_same_seed_same_labels_other_seed_other_labels(drive):
    _, a = drive(SimCrowdSupervisor(seed=7), TEST_SET[2], 30)
    _, b = drive(SimCrowdSupervisor(seed=7), TEST_SET[2], 30)
    _, c = drive(SimCrowdSupervisor(seed=8), TEST_SET[2], 30)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_labels_of_an_episode_do_not_depend_on_what_was_labelled_before(drive):
    alone = SimCrowdSupervisor(seed=1)
    _, first = drive(alone, TEST_SET[1], 20)
    busy = SimCrowdSupervisor(seed=1)
    drive(busy, TEST_SET[4], 20)  # another episode first
    _, after = drive(busy, TEST_SET[1], 20)
    assert np.array_equal(first, after)


def test_goes_around_a_blocking_obstacle_better_than_the_analytical_tier(drive, blocked_scene):
    analytical, _ = drive(AnalyticalSupervisor(), blocked_scene, 100)
    # The analytical tier reaches straight in and scoops the obstacle up with the goal.
    assert clutter_between_fingers(analytical) > 0
    assert analytical.outcome() == Outcome.TOUCH
    crowd = [drive(SimCrowdSupervisor(seed=s), blocked_scene, 100)[0].outcome() for s in range(8)]
    assert np.mean(crowd) > analytical.outcome()
    assert crowd.count(2) >= 5  # most workers turn the table and grasp the goal alone


def test_turns_the_table_when_the_lane_is_blocked(drive, blocked_scene):
    world, controls = drive(SimCrowdSupervisor(seed=0, p_no_detour=0.0), blocked_scene, 10)
    assert abs(world.state[3]) > np.radians(30)
    assert np.any(controls[:, 3] != 0)


def test_never_changes_the_world_it_is_shown():
    world = World(TEST_SET[3])
    for _ in range(5):
        world.step(np.array([0.0, 0.01, 0.0, 0.1]))
    before = world.snapshot()
    crowd = SimCrowdSupervisor(seed=0)
    crowd.control(Observation(world.state, render(world), world))
    assert world.snapshot() == before


def test_needs_the_world_and_refuses_bad_settings():
    world = World(TEST_SET[0])
    with pytest.raises(ValueError, match="obs.world"):
        SimCrowdSupervisor().control(Observation(world.state, render(world)))
    with pytest.raises(ValueError, match="p_lapse"):
        SimCrowdSupervisor(p_lapse=1.5)
    with pytest.raises(ValueError, match="seed"):
        SimCrowdSupervisor(seed=-1)
    with pytest.raises(ValueError, match="motor_noise"):
        SimCrowdSupervisor(motor_noise=float("nan"))
    with pytest.raises(ValueError, match="depth"):
        SimCrowdSupervisor(depth=0.5)


def test_grasps_on_an_empty_table(drive):
    empty = SceneConfig(goal_x=0.1, goal_y=0.1, goal_radius=0.03, name="constructed-empty")
    world, controls = drive(SimCrowdSupervisor(seed=0, p_lapse=0.0), empty, 100)
    assert world.outcome() == Outcome.ENCLOSED
    assert not np.any(controls[:, 3])  # nothing in the way: no reason to turn the table


def test_a_grasp_is_made_with_the_goal_well_between_the_fingers(drive):
    """Not stopped where the goal first counts as enclosed (just inside the finger tips): the
    feedback law reaches on, straight, to the plan's depth, then holds still."""
    empty = SceneConfig(goal_x=0.1, goal_y=0.1, goal_radius=0.03, name="constructed-empty")
    plan = Approach(turntable=0.0, opening=float(INITIAL_STATE[2]))

    class FeedbackLaw:
        def control(self, obs: Observation) -> np.ndarray:
            return approach_control(obs.world, obs.state, plan)

    world, controls = drive(FeedbackLaw(), empty, 100)
    assert world.outcome() == Outcome.ENCLOSED
    palm, ahead, _ = robot.arm_frame(world.state)
    along = float((world.goal_position() - palm) @ ahead)
    assert abs(along - DEFAULT_DEPTH) <= 2 * DEPTH_TOLERANCE
    assert robot.FINGER_LENGTH - along > 0.01  # a centimetre and more inside the tips
    assert not np.any(controls[-20:])  # then it holds
