"""The agreement metric between two supervisors' controls (DESIGN.md §3, the paper's X_{m,m+1})."""

import numpy as np
import pytest

from backend.sim.limits import STEP_BOUNDS
from backend.supervisors.agreement import (
    EPSILON_TILDE,
    HUMAN_COMPONENTS,
    agrees,
    control_distance,
    control_distances,
    disagreement,
)


def test_identical_controls_are_at_distance_zero():
    u = np.array([0.1, 0.005, -0.002, 0.05])
    assert control_distance(u, u) == 0.0


def test_distance_is_mean_squared_difference_in_normalised_units():
    # A full-bound difference on one of four components: (1 - 0)^2 / 4.
    u = np.zeros(4)
    v = np.array([STEP_BOUNDS[0], 0.0, 0.0, 0.0])
    assert control_distance(u, v) == pytest.approx(0.25)
    # Half the extension bound: 0.5^2 / 4.
    w = np.array([0.0, STEP_BOUNDS[1] / 2, 0.0, 0.0])
    assert control_distance(u, w) == pytest.approx(0.0625)


def test_distance_is_unit_free_across_components():
    # The same fraction of the bound costs the same, whatever the component's physical unit.
    u = np.zeros(4)
    per_component = [control_distance(u, np.eye(4)[i] * 0.3 * STEP_BOUNDS) for i in range(4)]
    assert np.allclose(per_component, per_component[0])


def test_agreement_threshold_is_epsilon_tilde():
    u = np.zeros(4)
    # RMS difference of 10% of the bound on every component is exactly ε̃ = 0.01.
    at_threshold = 0.1 * STEP_BOUNDS
    beyond = 0.11 * STEP_BOUNDS
    assert EPSILON_TILDE == 0.01
    assert agrees(u, at_threshold * (1 - 1e-9)).tolist() == [True]
    assert agrees(u, beyond).tolist() == [False]


def test_disagreement_is_share_of_states_beyond_threshold():
    a = np.zeros((4, 4))
    b = np.zeros((4, 4))
    b[1] = STEP_BOUNDS  # far apart
    b[3, 0] = STEP_BOUNDS[0]  # one full component apart: 0.25 > 0.01
    b[2, 1] = 0.05 * STEP_BOUNDS[1]  # 0.0025/4: agree
    assert disagreement(a, b) == pytest.approx(0.5)
    assert control_distances(a, b).shape == (4,)


def test_human_components_ignore_the_gripper_but_not_the_turntable():
    # people correct rotation, extension and the turntable; the gripper is the policy's own
    u = np.zeros(4)
    v = np.array([0.0, 0.0, STEP_BOUNDS[2], 0.0])
    assert control_distance(u, v, components=HUMAN_COMPONENTS) == 0.0
    assert control_distance(u, v) > EPSILON_TILDE
    w = np.array([0.0, 0.0, 0.0, STEP_BOUNDS[3]])
    assert control_distance(u, w, components=HUMAN_COMPONENTS) > EPSILON_TILDE


@pytest.mark.parametrize(
    ("a", "b", "message"),
    [
        (np.zeros(3), np.zeros(4), "4 components"),
        (np.zeros((2, 4)), np.zeros((3, 4)), "same shape"),
        (np.array([np.nan, 0, 0, 0]), np.zeros(4), "NaN"),
    ],
)
def test_bad_controls_are_refused_with_a_clear_error(a, b, message):
    with pytest.raises(ValueError, match=message):
        control_distances(a, b)


def test_bad_threshold_components_and_empty_input_are_refused():
    with pytest.raises(ValueError, match="epsilon_tilde"):
        agrees(np.zeros(4), np.zeros(4), epsilon_tilde=-1.0)
    with pytest.raises(ValueError, match="component"):
        control_distance(np.zeros(4), np.zeros(4), components=(4,))
    with pytest.raises(ValueError, match="at least one state"):
        disagreement(np.zeros((0, 4)), np.zeros((0, 4)))
