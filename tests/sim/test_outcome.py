"""The 0/1/2 outcome on constructed states: the goal placed by hand relative to the gripper."""

import math

import numpy as np
import pytest

from backend.sim import robot
from backend.sim.outcome import TOUCH_TOLERANCE, Outcome, outcome

R = 0.03  # goal radius


def _gripper_point(state: np.ndarray, along: float, left: float) -> np.ndarray:
    """A world point given in the gripper's frame (from the palm's front face, to the left)."""
    g = robot.arm_geometry(state)
    return g["palm_centre"] + along * g["direction"] + left * g["lateral"]


STATES = [
    np.array([0.0, 0.40, 0.10, 0.0]),
    np.array([0.6, 0.55, 0.12, 1.0]),  # rotated arm, turned table: the outcome only sees the arm
    np.array([-0.8, 0.30, 0.08, -2.0]),
]


@pytest.mark.parametrize("state", STATES)
def test_goal_between_the_fingers_is_enclosed(state):
    mid = _gripper_point(state, robot.FINGER_LENGTH / 2, 0.0)
    assert outcome(mid, R, state) == Outcome.ENCLOSED
    near_tip = _gripper_point(state, robot.FINGER_LENGTH - 0.001, 0.0)
    assert outcome(near_tip, R, state) == Outcome.ENCLOSED


@pytest.mark.parametrize("state", STATES)
def test_goal_far_from_the_gripper_is_not_touched(state):
    far = _gripper_point(state, robot.FINGER_LENGTH + R + 0.05, 0.0)
    assert outcome(far, R, state) == Outcome.NO_TOUCH


@pytest.mark.parametrize("state", STATES)
def test_goal_against_a_fingers_outer_face_touches(state):
    outer = state[2] / 2 + robot.FINGER_WIDTH
    along = robot.FINGER_LENGTH  # level with the tips, clear of the palm's rail
    touching = _gripper_point(state, along, outer + R)
    assert outcome(touching, R, state) == Outcome.TOUCH
    mirrored = _gripper_point(state, along, -(outer + R))
    assert outcome(mirrored, R, state) == Outcome.TOUCH
    apart = _gripper_point(state, along, outer + R + 2 * TOUCH_TOLERANCE)
    assert outcome(apart, R, state) == Outcome.NO_TOUCH


def test_goal_at_the_finger_tips_or_behind_the_palm_touches():
    state = STATES[0]
    half = state[2] / 2 + robot.FINGER_WIDTH / 2  # on a finger's centre line
    tip = _gripper_point(state, robot.FINGER_LENGTH + R, half)
    assert outcome(tip, R, state) == Outcome.TOUCH
    behind = _gripper_point(state, -robot.PALM_DEPTH - R, 0.05)
    assert outcome(behind, R, state) == Outcome.TOUCH


def test_goal_past_the_tips_is_not_enclosed():
    state = STATES[0]
    # centre past the tips, disc against the left finger's tip: in contact, not held
    p = _gripper_point(state, robot.FINGER_LENGTH + 0.01, state[2] / 2 - 0.01)
    assert outcome(p, R, state) == Outcome.TOUCH
    # centred in front of the opening, narrower than it: touches neither finger
    p = _gripper_point(state, robot.FINGER_LENGTH + 0.005, 0.0)
    assert outcome(p, R, state) == Outcome.NO_TOUCH


def test_disc_larger_than_the_opening_is_not_enclosed():
    state = np.array([0.0, 0.40, 0.03, 0.0])  # opening 3 cm, disc 6 cm across
    mid = _gripper_point(state, robot.FINGER_LENGTH / 2, 0.0)
    assert outcome(mid, R, state) == Outcome.TOUCH


def test_outcome_is_invariant_to_rotating_the_arm_about_its_base():
    base = np.array([0.0, 0.45, 0.11, 0.0])
    for angle in np.linspace(-0.8, 0.8, 9):
        s = base.copy()
        s[0] = angle
        for along, left in [(0.03, 0.0), (0.03, 0.09), (0.2, 0.0)]:
            expected = outcome(_gripper_point(base, along, left), R, base)
            assert outcome(_gripper_point(s, along, left), R, s) == expected


@pytest.mark.parametrize("radius", [0.0, -0.01, math.inf, math.nan])
def test_invalid_goal_radius_is_refused(radius):
    with pytest.raises(ValueError, match="goal_radius"):
        outcome(np.zeros(2), radius, STATES[0])


def test_state_of_the_wrong_shape_is_refused():
    with pytest.raises(ValueError, match="shape"):
        outcome(np.zeros(2), R, np.zeros(3))


def _square(centre: np.ndarray, half: float) -> np.ndarray:
    return centre + half * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


@pytest.mark.parametrize("state", STATES)
def test_clutter_caught_between_the_fingers_spoils_the_grasp(state):
    goal = _gripper_point(state, robot.FINGER_LENGTH * 0.7, 0.0)
    caught = _square(_gripper_point(state, robot.FINGER_LENGTH * 0.15, 0.0), 0.01)
    assert outcome(goal, R, state, [caught]) == Outcome.TOUCH


@pytest.mark.parametrize("state", STATES)
def test_clutter_outside_the_fingers_leaves_the_grasp_clean(state):
    goal = _gripper_point(state, robot.FINGER_LENGTH / 2, 0.0)
    beside = _square(_gripper_point(state, robot.FINGER_LENGTH / 2, state[2] / 2 + 0.05), 0.01)
    ahead = _square(_gripper_point(state, robot.FINGER_LENGTH + 0.03, 0.0), 0.01)
    assert outcome(goal, R, state, [beside, ahead]) == Outcome.ENCLOSED
