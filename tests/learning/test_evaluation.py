"""Evaluation of policies and supervisors on the test set, over two processes as over one."""

from __future__ import annotations

import pytest
import torch

from backend.learning.evaluation import PolicyFile, evaluate, score_confidence_interval
from backend.learning.policy import Policy, PolicyController, build_policy
from backend.sim.scenes import TEST_SET
from backend.supervisors.analytical import AnalyticalSupervisor

# A small keypoint network (the default kind): it acts on the frame and the robot's state.
TINY = {"channels": 8, "keypoints": 4, "hidden": 16, "pool": 4}
CONFIGS = list(TEST_SET[:6])


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory):
    torch.manual_seed(1)
    path = tmp_path_factory.mktemp("policy") / "policy.pt"
    policy = build_policy("keypoint", **TINY)
    with torch.no_grad():  # a new policy holds still: make it move, so episodes differ
        policy.head[-1].weight.mul_(100)
    policy.save(path, version=0)
    return path


def test_a_policy_scores_the_same_over_two_processes_as_in_one(policy_file):
    parallel = evaluate(PolicyFile(policy_file), CONFIGS, processes=2)
    serial = evaluate(PolicyFile(policy_file), CONFIGS, processes=1)
    assert parallel == serial
    assert len(parallel.outcomes) == len(CONFIGS)
    assert set(parallel.outcomes) <= {0, 1, 2}


def test_a_supervisor_scores_over_two_processes_as_ladder_sim_evaluate_scores_it():
    from backend.supervisors.evaluate import evaluate_supervisor

    analytical = AnalyticalSupervisor()
    result = evaluate(analytical, processes=2)  # the default: the whole test set
    assert len(result.outcomes) == len(TEST_SET) == 20
    assert result.outcomes == evaluate_supervisor(analytical, TEST_SET)
    assert result.score == pytest.approx(sum(result.outcomes) / 20)
    assert result.fraction == pytest.approx(result.score / 2)


def test_a_noisy_supervisor_scores_the_same_over_two_processes_as_in_one():
    from backend.supervisors.sim_crowd import SimCrowdSupervisor

    crowd = SimCrowdSupervisor(seed=5)  # its noise restarts from each episode's seed
    assert evaluate(crowd, CONFIGS, processes=2) == evaluate(crowd, CONFIGS, processes=1)


def test_bad_evaluations_are_refused_with_a_clear_error(policy_file, tmp_path):
    controller = PolicyController(Policy.load(policy_file))
    with pytest.raises(ValueError, match="at least one configuration"):
        evaluate(controller, [])
    with pytest.raises(ValueError, match="processes"):
        evaluate(controller, CONFIGS, processes=0)
    with pytest.raises(ValueError, match="neither a controller"):
        evaluate(42, CONFIGS)
    with pytest.raises(ValueError, match="no policy file"):
        PolicyFile(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="cannot be sent to worker processes"):
        evaluate(lambda: AnalyticalSupervisor(), CONFIGS, processes=2)
    # In one process a lambda factory is fine.
    assert len(evaluate(lambda: AnalyticalSupervisor(), CONFIGS[:1], processes=1).outcomes) == 1


def test_the_confidence_interval_brackets_the_score_and_narrows_with_agreement():
    mixed = [0, 1, 2, 2, 1, 0, 2, 2, 1, 2, 0, 2, 2, 1, 2, 2, 0, 1, 2, 2]
    lo, hi = score_confidence_interval(mixed)
    score = sum(mixed) / len(mixed)
    assert 0 <= lo < score < hi <= 2
    assert score_confidence_interval(mixed) == (lo, hi)  # reproducible
    assert score_confidence_interval([2] * 20) == (2.0, 2.0)
    wide = score_confidence_interval(mixed[:5] * 1)
    assert wide[1] - wide[0] > hi - lo  # fewer configurations, less certainty
    with pytest.raises(ValueError, match="0, 1 or 2"):
        score_confidence_interval([3])
    with pytest.raises(ValueError, match="non-empty"):
        score_confidence_interval([])
