"""Labels for a policy's roll-out: a tier's control on what it corrects, the policy's elsewhere.

The simulated people correct what the labelling page lets a person correct (rotation, extension,
turntable; DESIGN.md §3): the gripper component of their label is the policy's own control,
whether they ride along or label the stored roll-out later. The analytical tier is a program and
keeps its full control.
"""

from __future__ import annotations

import numpy as np
import pytest

from backend.learning.rollouts import label_rollout, rollout
from backend.sim.limits import STEP_BOUNDS
from backend.sim.scenes import TEST_SET
from backend.supervisors.agreement import ALL_COMPONENTS, HUMAN_COMPONENTS
from backend.supervisors.analytical import AnalyticalSupervisor
from backend.supervisors.base import Observation, as_label, corrected_components
from backend.supervisors.sim_crowd import SimCrowdSupervisor
from backend.supervisors.sim_expert import SimExpertSupervisor

STEPS = 6


class ClosingPolicy:
    """A stand-in policy that reaches in and closes the gripper every step."""

    def control(self, obs: Observation) -> np.ndarray:
        return np.array([0.01, 0.5 * STEP_BOUNDS[1], -STEP_BOUNDS[2], 0.0])


def test_which_components_each_tier_corrects():
    assert HUMAN_COMPONENTS == (0, 1, 3)
    assert corrected_components(SimCrowdSupervisor()) == HUMAN_COMPONENTS
    assert corrected_components(SimExpertSupervisor()) == HUMAN_COMPONENTS
    assert corrected_components(AnalyticalSupervisor()) == ALL_COMPONENTS
    label = as_label(SimCrowdSupervisor(), np.array([1.0, 2.0, 3.0, 4.0]), np.full(4, 9.0))
    assert label.tolist() == [1.0, 2.0, 9.0, 4.0]


@pytest.mark.parametrize(
    "make",
    [
        lambda: SimCrowdSupervisor(seed=3),
        lambda: SimExpertSupervisor(samples=4, iterations=1, horizon=20),
    ],
)
def test_a_simulated_persons_label_keeps_the_policys_gripper(make):
    policy = ClosingPolicy()
    ridden = rollout(policy, TEST_SET[2], seed=5, supervisor=make(), keep_worlds=True, steps=STEPS)
    labels = ridden.supervisor_controls
    np.testing.assert_array_equal(labels[:, 2], ridden.policy_controls[:, 2])
    assert np.all(labels[:, 2] == -STEP_BOUNDS[2])
    # the same labels when the stored roll-out is labelled later, as the worker does
    np.testing.assert_array_equal(label_rollout(make(), ridden), labels)


def test_under_beta_mixing_the_gripper_executed_is_the_policys():
    done = rollout(
        ClosingPolicy(), TEST_SET[1], seed=2, beta=1.0, supervisor=SimCrowdSupervisor(), steps=4
    )
    assert done.mixed_steps.all()
    np.testing.assert_allclose(done.executed_controls[:, 2], -STEP_BOUNDS[2])


class DelayedPolicy:
    """Agrees with a supervisor (the policy's own controls are its) for `agree` steps, then
    turns the turntable the wrong way at full speed."""

    def __init__(self, supervisor, agree: int) -> None:
        self.supervisor, self.agree, self.t = supervisor, agree, 0

    def control(self, obs: Observation) -> np.ndarray:
        self.t += 1
        if self.t <= self.agree:
            return self.supervisor.control(obs)
        return np.array([0.0, 0.0, 0.0, -STEP_BOUNDS[3]])


def test_the_supervisor_takes_over_where_the_policy_first_goes_wrong():
    analytical = AnalyticalSupervisor()
    done = rollout(
        DelayedPolicy(AnalyticalSupervisor(), agree=3),
        TEST_SET[0],
        seed=1,
        supervisor=analytical,
        steps=STEPS,
        takeover=0.5,
    )
    assert done.takeover_step == 3
    assert done.mixed_steps.tolist() == [False] * 3 + [True] * (STEPS - 3)
    # from the takeover on the supervisor drives: what ran is its label, not the policy's turn
    np.testing.assert_allclose(
        done.executed_controls[3:], done.supervisor_controls[3:], atol=1e-6 * STEP_BOUNDS.max()
    )
    assert np.all(done.policy_controls[3:, 3] == -STEP_BOUNDS[3])
    untouched = rollout(
        DelayedPolicy(AnalyticalSupervisor(), agree=STEPS),
        TEST_SET[0],
        seed=1,
        supervisor=analytical,
        steps=STEPS,
        takeover=0.5,
    )
    assert untouched.takeover_step is None and not untouched.mixed_steps.any()
    with pytest.raises(ValueError, match="takeover needs supervisor"):
        rollout(ClosingPolicy(), TEST_SET[0], seed=1, steps=STEPS, takeover=0.5)


def test_the_analytical_tier_keeps_its_own_gripper_control():
    done = rollout(
        ClosingPolicy(), TEST_SET[0], seed=1, supervisor=AnalyticalSupervisor(), steps=STEPS
    )
    assert np.all(done.supervisor_controls[:, 2] == STEP_BOUNDS[2])  # it opens the gripper


def test_action_noise_perturbs_what_is_executed_not_the_labels():
    """DART demonstrations: the tier's own controls are the labels; the robot executes them
    perturbed on every joint but the gripper, and the same seed perturbs the same way."""
    analytical = AnalyticalSupervisor()
    clean = rollout(analytical, TEST_SET[3], seed=4, supervisor=analytical, steps=STEPS)
    noisy = rollout(
        analytical, TEST_SET[3], seed=4, supervisor=analytical, steps=STEPS, action_noise=0.3
    )
    again = rollout(
        analytical, TEST_SET[3], seed=4, supervisor=analytical, steps=STEPS, action_noise=0.3
    )
    np.testing.assert_array_equal(noisy.supervisor_controls, noisy.policy_controls)
    np.testing.assert_array_equal(noisy.executed_controls, again.executed_controls)
    moved = np.abs(noisy.executed_controls - noisy.policy_controls) > 1e-6
    assert moved[:, [0, 1, 3]].any() and not moved[:, 2].any()
    assert not np.array_equal(noisy.states, clean.states)  # the world went where it was pushed
    np.testing.assert_allclose(clean.executed_controls, clean.policy_controls, atol=1e-6)
    with pytest.raises(ValueError, match="action_noise"):
        rollout(analytical, TEST_SET[3], seed=4, steps=1, action_noise=-0.1)
