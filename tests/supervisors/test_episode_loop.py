"""The one episode loop (evaluate.drive) that evaluation, roll-outs and the hierarchy share."""

from __future__ import annotations

import numpy as np

from backend.learning.rollouts import rollout
from backend.sim.limits import T
from backend.sim.scenes import TEST_SET
from backend.supervisors.analytical import AnalyticalSupervisor
from backend.supervisors.base import Observation
from backend.supervisors.evaluate import drive, env_action, make_env, run_episode


def test_the_loop_asks_for_every_step_of_the_episode_and_stops_after_steps():
    supervisor, seen = AnalyticalSupervisor(), []

    def act(t: int, obs: Observation) -> np.ndarray:
        seen.append(t)
        assert obs.state.dtype == np.float64 and obs.world is not None
        return env_action(supervisor.control(obs))

    env = make_env()
    try:
        outcome = drive(env, TEST_SET[0], act, seed=3)
        assert seen == list(range(T))
        assert outcome == run_episode(env, AnalyticalSupervisor(), TEST_SET[0], seed=3)
        seen.clear()
        drive(env, TEST_SET[0], act, steps=5)
        assert seen == [0, 1, 2, 3, 4]
    finally:
        env.close()


def test_a_roll_out_and_an_evaluation_episode_are_the_same_episode():
    env = make_env()
    try:
        frames: list[np.ndarray] = []
        outcome = run_episode(
            env, AnalyticalSupervisor(), TEST_SET[4], seed=2, on_frame=frames.append
        )
    finally:
        env.close()
    done = rollout(AnalyticalSupervisor(), TEST_SET[4], seed=2)
    assert done.outcome == outcome
    np.testing.assert_array_equal(done.frames, np.stack(frames[:T]))


def test_an_action_is_the_clipped_scaled_control_in_float32():
    action = env_action(np.array([10.0, -10.0, 0.0, 0.0]), noise=np.array([0.0, 0.5, 0.25, 0.0]))
    assert action.dtype == np.float32
    assert action.tolist() == [1.0, -0.5, 0.25, 0.0]
