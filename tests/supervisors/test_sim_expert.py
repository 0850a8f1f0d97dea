"""The simulated expert: a look-ahead planner that grasps, stays in bounds, leaves worlds alone."""

import numpy as np
import pytest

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
    Approach,
    SimCrowdSupervisor,
    approach_control,
    clutter_between_fingers,
    scene_key,
)
from backend.supervisors.sim_expert import SimExpertSupervisor
from backend.supervisors.tiers import COST_PER_DEMO

# A lighter planner keeps the suite fast; the experiment uses the defaults.
QUICK = {"samples": 4, "iterations": 1, "horizon": 30}


def test_is_a_supervisor_of_its_tier_with_the_tier_cost():
    expert = make_supervisor("sim_expert", seed=2)
    assert isinstance(expert, Supervisor)
    assert expert.tier == "sim_expert"
    assert expert.cost_per_demo == COST_PER_DEMO["sim_expert"]


def test_encloses_the_goal_on_an_easy_scene(drive, easy_scene):
    world, controls = drive(SimExpertSupervisor(seed=0), easy_scene, 60)
    assert world.outcome() == Outcome.ENCLOSED
    assert clutter_between_fingers(world) == 0.0
    assert np.all(np.abs(controls) <= STEP_BOUNDS)


def test_holds_the_gripper_and_plans_with_the_opening_it_holds(drive, easy_scene):
    assert SimExpertSupervisor.corrects == HUMAN_COMPONENTS
    expert = SimExpertSupervisor(seed=0, **QUICK)
    world, controls = drive(expert, easy_scene, 20)
    assert np.all(controls[:, 2] == 0.0)
    assert world.state[2] == INITIAL_STATE[2]
    assert all(r.plan.opening == INITIAL_STATE[2] for r in expert.last_rollouts)


def test_grasps_cleanly_where_the_analytical_tier_scoops_up_clutter(drive, blocked_scene):
    analytical, _ = drive(AnalyticalSupervisor(), blocked_scene, 100)
    expert, _ = drive(SimExpertSupervisor(seed=0, **QUICK), blocked_scene, 100)
    assert analytical.outcome() < Outcome.ENCLOSED
    assert expert.outcome() == Outcome.ENCLOSED


def test_never_mutates_the_world_it_is_given():
    world = World(TEST_SET[2])
    for _ in range(8):
        world.step(np.array([0.05, 0.01, 0.0, 0.1]))
    before, t, state = world.snapshot(), world.t, world.state
    expert = SimExpertSupervisor(seed=0, **QUICK)
    expert.control(Observation(world.state, render(world), world))
    assert world.snapshot() == before
    assert world.t == t and np.array_equal(world.state, state)
    assert len(expert.last_rollouts) >= 1  # it did simulate, on copies


def test_same_seed_same_labels(drive):
    _, a = drive(SimExpertSupervisor(seed=4, **QUICK), TEST_SET[6], 6)
    _, b = drive(SimExpertSupervisor(seed=4, **QUICK), TEST_SET[6], 6)
    assert np.array_equal(a, b)


def test_warm_start_carries_the_plan_between_consecutive_frames(drive):
    expert = SimExpertSupervisor(seed=0, **QUICK)
    drive(expert, TEST_SET[1], 3)
    plans = [r.plan for r in expert.last_rollouts]
    assert expert._incumbent in plans
    # The incumbent of frame t-1 is the first candidate tried at frame t.
    world = World(TEST_SET[1])
    expert.reset()
    expert.control(Observation(world.state, render(world), world))
    first = expert._incumbent
    world.step(expert.control(Observation(world.state, render(world), world)))
    expert.control(Observation(world.state, render(world), world))
    assert expert.last_rollouts[0].plan == first


def test_needs_the_world_and_refuses_bad_settings():
    world = World(TEST_SET[0])
    with pytest.raises(ValueError, match="obs.world"):
        SimExpertSupervisor().control(Observation(world.state, render(world)))
    with pytest.raises(ValueError, match="elites"):
        SimExpertSupervisor(samples=2, elites=3)
    with pytest.raises(ValueError, match="horizon"):
        SimExpertSupervisor(horizon=0)
    with pytest.raises(ValueError, match="seed"):
        SimExpertSupervisor(seed=-3)


@pytest.mark.slow
def test_tiers_are_ordered_on_a_few_test_configurations(drive):
    """analytical < sim_crowd < sim_expert where clutter is in the way.

    Configurations where the analytical tier scoops up clutter; the crowd is three simulated
    workers per configuration (seeds), as in the experiment.
    """
    configs = {i: TEST_SET[i] for i in (1, 2, 4, 9)}
    analytical = np.mean(
        [drive(AnalyticalSupervisor(), c, 100)[0].outcome() for c in configs.values()]
    )
    crowd = np.mean(
        [
            drive(SimCrowdSupervisor(seed=i + 1000 * w), c, 100)[0].outcome()
            for i, c in configs.items()
            for w in range(3)
        ]
    )
    expert = np.mean(
        [drive(SimExpertSupervisor(seed=i), c, 100)[0].outcome() for i, c in configs.items()]
    )
    assert analytical < crowd < expert
    assert expert == Outcome.ENCLOSED


def test_holds_a_clean_grasp_whatever_table_angle_it_had_planned(drive, easy_scene):
    # On a policy's roll-out the policy may reach a clean grasp at another table angle than the
    # expert's plan; the label there is "hold", not "let go and turn" (which would teach the
    # policy to undo its grasps under DAgger).
    world, _ = drive(SimExpertSupervisor(seed=0, **QUICK), easy_scene, 60)
    assert world.outcome() == Outcome.ENCLOSED
    elsewhere = Approach(turntable=float(world.state[3]) + 1.0, opening=float(world.state[2]))
    assert np.all(approach_control(world, world.state, elsewhere) == 0.0)

    expert = SimExpertSupervisor(seed=0, **QUICK)
    expert._incumbent, expert._scene, expert._last_t = elsewhere, scene_key(world), world.t - 1
    label = expert.control(Observation(world.state, render(world), world))
    assert np.all(label == 0.0)


def test_carry_on_also_weighs_reaching_in_at_the_present_table_angle(blocked_scene):
    # Where the by-eye plan turns the table, carry_on adds reaching in from where it stands
    # to the plans the look-ahead weighs (on a policy's roll-out: carrying on where it works).
    world = World(blocked_scene)
    obs = Observation(world.state, render(world), world)
    present = float(world.state[3])
    for carry_on in (False, True):
        expert = SimExpertSupervisor(seed=0, carry_on=carry_on, **QUICK)
        expert.control(obs)
        tried = [r.plan.turntable for r in expert.last_rollouts]
        assert tried[0] != present  # the by-eye plan turns here
        assert (present in tried) == carry_on


def test_hold_turn_keeps_the_scene_s_first_table_angle_wherever_the_policy_turns(blocked_scene):
    # A policy's roll-out: the table turned a long way from the expert's plan. The expert that
    # holds its turn plans only the reach at the angle it chose at the scene's first frame.
    for hold_turn in (False, True):
        expert = SimExpertSupervisor(seed=0, hold_turn=hold_turn, **QUICK)
        world = World(blocked_scene)
        expert.control(Observation(world.state, render(world), world))
        chosen = expert._incumbent.turntable
        away = -1.0 if chosen > float(world.state[3]) else 1.0
        for _ in range(12):  # the policy turns the other way, out of order for the warm start
            world.step(np.array([0.0, 0.0, 0.0, away * STEP_BOUNDS[3]]))
        expert.control(Observation(world.state, render(world), world))
        tried = {r.plan.turntable for r in expert.last_rollouts}
        assert (tried == {chosen}) == hold_turn
    expert.reset()
    assert expert._held_turn is None  # a new episode plans its turn afresh
