"""The cost to reach expert-only's score: a point on the mean curve, a bootstrap over seeds."""

from __future__ import annotations

import math

import numpy as np

from backend.experiments.results import cost_to_reach, first_cost_reaching, resampled_ratios


def condition(name, curves):
    """A summarised condition as results.summarise_condition leaves it: per-seed (cost, score)."""
    return {
        "name": name,
        "_per_seed": curves,
        "score_mean": sum(c[-1][1] for c in curves) / len(curves),
        "cost_mean": sum(c[-1][0] for c in curves) / len(curves),
    }


EXPERT = condition("expert_only", [[(1.0, 0.5), (2.0, 1.0)], [(1.0, 0.7), (2.0, 1.2)]])


def test_the_cost_is_where_the_mean_curve_first_reaches_expert_onlys_score():
    cheap = condition("cheap", [[(0.1, 0.9), (0.2, 1.2)], [(0.1, 1.5), (0.2, 1.6)]])
    reach = cost_to_reach(cheap, EXPERT)
    assert reach["target_score"] == 1.1 and reach["cost"] == 0.1
    assert reach["ratio"] == 0.05 and reach["expert_only_cost"] == 2.0
    lo, hi = reach["ratio_ci95"]
    assert lo <= 0.05 <= hi and reach["reached_in_resamples"] == 1.0


def test_a_curve_that_never_gets_there_has_no_cost_and_no_interval():
    low = condition("low", [[(0.1, 0.1), (0.2, 0.2)], [(0.1, 0.0), (0.2, 0.3)]])
    reach = cost_to_reach(low, EXPERT)
    assert reach["cost"] is None and reach["ratio"] is None
    assert reach["ratio_ci95"] == [None, None] and reach["reached_in_resamples"] == 0.0
    assert math.isinf(first_cost_reaching(np.array([0.1, 0.2]), np.array([0.1, 0.2]), 1.0))


def test_resamples_that_do_not_reach_the_score_are_infinite_and_open_the_interval():
    # One seed gets there and one does not: resamples of the second alone never reach it.
    split = condition("split", [[(0.1, 1.5), (0.2, 1.6)], [(0.1, 0.1), (0.2, 0.2)]])
    ratios = resampled_ratios(split, EXPERT)
    assert ratios.shape == (2000,) and math.isinf(ratios.max()) and math.isfinite(ratios.min())
    reach = cost_to_reach(split, EXPERT)
    assert reach["ratio_ci95"][0] == 0.05 and reach["ratio_ci95"][1] is None
    assert 0.0 < reach["reached_in_resamples"] < 1.0
    assert reach == cost_to_reach(split, EXPERT)  # seeded


def test_one_seed_on_each_side_is_the_same_every_resample():
    one = condition("one", [[(0.5, 0.4), (1.0, 0.9)]])
    reach = cost_to_reach(one, condition("expert_only", [[(1.0, 0.5), (2.0, 0.8)]]))
    assert reach["cost"] == 1.0 and reach["ratio"] == 0.5 and reach["ratio_ci95"] == [0.5, 0.5]
