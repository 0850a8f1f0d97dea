"""Hierarchical DAgger: the loop moves up on ε, on K and on exhausted demos; costs; settings;
plans that a driver can wait on, persist and resume; roll-outs the worker can label later."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from backend.learning.dagger import (
    CONVERGED,
    DEMOS_EXHAUSTED,
    MAX_ROUNDS,
    HierarchicalDAgger,
    RoundPlan,
    run_offline,
    until_diverged,
)
from backend.learning.dataset import LabelledDataset
from backend.learning.policy import PaperArchitecture, Policy, PolicyController, build_policy
from backend.learning.rollouts import label_rollout, rollout
from backend.learning.spec import RunSpec
from backend.sim.limits import STEP_BOUNDS, T
from backend.sim.scenes import TEST_SET
from backend.supervisors.analytical import AnalyticalSupervisor
from backend.supervisors.sim_crowd import SimCrowdSupervisor
from backend.supervisors.tiers import COST_PER_DEMO

# A small network so that rounds train in well under a second; the loop is the same.
TINY = PaperArchitecture(conv_channels=2, kernel=11, hidden=16, stride=8)
HISTORY_KEYS = {"tier", "round", "demos", "labels", "loss", "cumulative_cost", "policy_version"}


def tiny_policy(seed: int = 0) -> Policy:
    torch.manual_seed(seed)
    return build_policy(TINY)


def config(**overrides) -> RunSpec:
    """A small run; tiers as (tier, demos[, cost_per_demo]) for brevity."""
    settings = {
        "name": "test",
        "tiers": [("analytical", 4), ("crowd", 4)],
        "strategy": "aggregate",
        "epsilon": 0.0,
        "max_rounds_per_tier": 10,
        "rollouts_per_round": 1,
        "min_iterations": 2,
        "max_iterations": 2,
        "batch_size": 16,
        "seed": 0,
        "clutter": (0, 2),
    }
    settings.update(overrides)
    settings["tiers"] = [
        dict(zip(("tier", "demos", "cost_per_demo"), t, strict=False))
        if isinstance(t, tuple)
        else t
        for t in settings["tiers"]
    ]
    return RunSpec(**settings)


def crowd_labels(done) -> np.ndarray:
    """What a person gives on the labelling page: a rotation and extension correction (here the
    analytical tier's), with the gripper and turntable left at the policy's own control."""
    labels = done.supervisor_controls.copy()
    labels[:, 2:] = done.policy_controls[:, 2:]
    return labels


def roll_out(loop: HierarchicalDAgger, plan, *, beta: float = 0.0) -> list:
    """The plan's roll-outs by the loop's policy (mixed with the supervisor's at `beta`), the
    analytical supervisor riding along: its labels are each roll-out's supervisor_controls."""
    controller, analytical = PolicyController(loop.policy), AnalyticalSupervisor()
    return [
        rollout(controller, s.config, seed=s.seed, beta=beta, supervisor=analytical)
        for s in plan.rollouts
    ]


def drive(loop: HierarchicalDAgger, label=None) -> list:
    """A driver like the worker's: roll out what the plan says, get labels, complete the round.

    The analytical supervisor rides along in every roll-out (for β and for its labels); a
    `label(plan, rollout)` function stands in for people where the tier is a human one.
    """
    records = []
    while (plan := loop.plan_round()) is not None:
        done = roll_out(loop, plan, beta=plan.beta)
        if plan.tier == "analytical":
            labels = [r.supervisor_controls for r in done]
        else:
            labels = [(label or (lambda p, r: crowd_labels(r)))(plan, r) for r in done]
        records.append(loop.complete_round(plan, done, labels))
    return records


# --- moving up the hierarchy ------------------------------------------------------------------


def test_a_tier_whose_loss_is_within_epsilon_hands_over_after_one_round():
    loop = HierarchicalDAgger(config(epsilon=1e6), tiny_policy())
    records = drive(loop)
    assert [(r.tier, r.round, r.advance) for r in records] == [
        ("analytical", 1, CONVERGED),
        ("crowd", 1, CONVERGED),
    ]
    assert loop.done and loop.plan_round() is None
    entries = json.loads(json.dumps([r.to_dict() for r in loop.history]))
    assert all(set(e) >= HISTORY_KEYS for e in entries)


def test_a_tier_that_never_reaches_epsilon_hands_over_after_k_rounds():
    loop = HierarchicalDAgger(
        config(tiers=[("analytical", 50), ("crowd", 50)], max_rounds_per_tier=2),
        tiny_policy(),
    )
    records = drive(loop)
    assert [(r.tier, r.round, r.advance) for r in records] == [
        ("analytical", 1, None),
        ("analytical", 2, MAX_ROUNDS),
        ("crowd", 1, None),
        ("crowd", 2, MAX_ROUNDS),
    ]
    assert all(r.loss > 0 for r in records)


def test_a_tier_hands_over_when_its_demonstrations_run_out():
    loop = HierarchicalDAgger(
        config(tiers=[("analytical", 3), ("crowd", 1)], rollouts_per_round=2), tiny_policy()
    )
    records = drive(loop)
    # The cap bounds the last round: 2 + 1 analytical demos, then the crowd's single one.
    assert [(r.tier, r.demos, r.advance) for r in records] == [
        ("analytical", 2, None),
        ("analytical", 1, DEMOS_EXHAUSTED),
        ("crowd", 1, DEMOS_EXHAUSTED),
    ]
    assert loop.demos_used == {"analytical": 3, "crowd": 1}


def test_the_loss_is_measured_before_retraining_on_this_rounds_states():
    loop = HierarchicalDAgger(config(tiers=[("analytical", 2)]), tiny_policy())
    plan = loop.plan_round()
    done = roll_out(loop, plan)
    labels = [r.supervisor_controls for r in done]
    frames = np.concatenate([r.frames for r in done])
    stacked = np.concatenate(labels)
    from backend.learning.training import mean_loss

    before = mean_loss(loop.policy, frames, stacked)
    record = loop.complete_round(plan, done, labels)
    assert record.loss == pytest.approx(before)
    assert record.labels == T and record.policy_version == 1


# --- costs and history --------------------------------------------------------------------------


def test_costs_add_up_to_demos_times_cost_per_demo():
    tiers = [("analytical", 3), ("crowd", 2, 0.25)]
    loop = HierarchicalDAgger(config(tiers=tiers, rollouts_per_round=2), tiny_policy())
    records = drive(loop)
    assert [(r.tier, r.demos) for r in records] == [
        ("analytical", 2),
        ("analytical", 1),
        ("crowd", 2),
    ]
    expected = 3 * COST_PER_DEMO["analytical"] + 2 * 0.25
    assert loop.cumulative_cost == pytest.approx(expected)
    running = 0.0
    for r in records:
        per_demo = COST_PER_DEMO["analytical"] if r.tier == "analytical" else 0.25
        assert r.cost == pytest.approx(r.demos * per_demo)
        running += r.cost
        assert r.cumulative_cost == pytest.approx(running)
    assert [r.policy_version for r in records] == [1, 2, 3]


# --- settings -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"tiers": [("foo", 3)]}, "tiers"),
        ({"tiers": [("analytical", -1)]}, "tiers"),
        ({"tiers": [("analytical", 0)]}, "tiers"),
        ({"tiers": []}, "tiers"),
        ({"tiers": [("analytical", 2), ("analytical", 2)]}, "tiers"),
        ({"strategy": "greedy"}, "strategy"),
        ({"epsilon": -0.1}, "epsilon"),
        ({"epsilon": float("nan")}, "epsilon"),
        ({"eps_agree": -1.0}, "eps_agree"),
        ({"max_rounds_per_tier": 0}, "max_rounds_per_tier"),
        ({"rollouts_per_round": 0}, "rollouts_per_round"),
        ({"beta": 1.5}, "beta"),
        ({"beta": 0.5}, "beta"),  # people cannot drive the robot during a roll-out
        ({"clutter": (3, 1)}, "clutter"),
        ({"shapes": "odd"}, "shapes"),
        ({"tiers": [("analytical", 2, -1.0)]}, "tiers"),
        ({"seed": -1}, "seed"),
        ({"seed": 2**32}, "seed"),
        ({"min_iterations": 5, "max_iterations": 4}, "max_iterations"),
        ({"optimizer": "bogus"}, "optimizer"),
        ({"network": "resnet"}, "network"),
        ({"supervisors": {"sim_expert": {"samples": 0}}}, "supervisors"),
        ({"supervisors": {"crowd": {}}}, "supervisors"),
        ({"iterations": 3}, "iterations"),  # not a setting: training runs for epochs
    ],
)
def test_bad_settings_are_refused_naming_the_field(overrides, field):
    with pytest.raises(ValidationError) as refused:
        config(**overrides)
    assert field in {str(e["loc"][0]) for e in refused.value.errors() if e["loc"]}


def test_settings_round_trip_through_json_and_accept_the_api_run_body():
    cfg = config(tiers=[("analytical", 4), ("crowd", 3, 0.2)], strategy="transfer_agree")
    assert RunSpec.model_validate(json.loads(cfg.model_dump_json())) == cfg
    body = {
        "name": "demo",
        "tiers": [{"tier": "analytical", "demos": 100}, {"tier": "crowd", "demos": 60}],
        "strategy": "transfer_agree",
        "epsilon": 0.05,
        "rollouts_per_round": 10,
        "seed": 0,
    }
    from_api = RunSpec.model_validate(body)
    assert [(t.tier, t.demos, t.cost) for t in from_api.tiers] == [
        ("analytical", 100, COST_PER_DEMO["analytical"]),
        ("crowd", 60, COST_PER_DEMO["crowd"]),
    ]
    with pytest.raises(ValidationError, match="colour"):
        RunSpec.model_validate({**body, "colour": "red"})


def test_a_budget_trims_the_last_round_and_finishes_the_run_offline(capsys):
    # 0.01 per analytical demonstration: two in round 1, then only one more is affordable.
    policy, history = run_offline(
        config(
            tiers=[("analytical", 10)], rollouts_per_round=2, budget=0.03, max_rounds_per_tier=5
        ),
        {"analytical": AnalyticalSupervisor()},
        policy=tiny_policy(),
        progress=False,
    )
    assert [r.demos for r in history] == [2, 1]
    assert history[-1].cumulative_cost == pytest.approx(0.03)


def test_plans_cut_to_a_budget_complete_and_seeds_are_in_the_unsigned_range():
    loop = HierarchicalDAgger(config(tiers=[("analytical", 10)], rollouts_per_round=4, budget=0.02))
    plan = loop.plan_round(spent=0.0)  # what a driver's ledger says
    assert plan.demos == 2
    assert all(0 <= s.seed < 2**32 for s in plan.rollouts)
    done = roll_out(loop, plan)
    loop.complete_round(plan, done, [r.supervisor_controls for r in done])
    assert loop.plan_round(spent=0.02) is None and loop.state_dict()["stopped"] == "budget"


# --- a driver that waits, persists and resumes ------------------------------------------------


def test_a_plan_is_reproducible_and_survives_json():
    loop = HierarchicalDAgger(config(rollouts_per_round=2), tiny_policy())
    plan = loop.plan_round()
    assert plan == loop.plan_round()
    assert RoundPlan.from_dict(json.loads(json.dumps(plan.to_dict()))) == plan
    assert (plan.tier, plan.round, plan.global_round, plan.policy_version) == (
        "analytical",
        1,
        1,
        0,
    )
    assert plan.beta == 1.0  # DAgger's first iteration: the first tier demonstrates
    assert [s.rollout_id for s in plan.rollouts] == [0, 1]
    assert len({s.config for s in plan.rollouts}) == 2


def test_a_round_completes_once_and_only_while_current():
    loop = HierarchicalDAgger(config(tiers=[("analytical", 4)]), tiny_policy())
    plan = loop.plan_round()
    done = roll_out(loop, plan)
    labels = [r.supervisor_controls for r in done]
    loop.complete_round(plan, done, labels)
    with pytest.raises(ValueError, match="not the current one"):
        loop.complete_round(plan, done, labels)  # a retried job must not apply it twice
    assert len(loop.history) == 1


def test_labels_of_the_wrong_shape_or_out_of_bounds_are_refused():
    loop = HierarchicalDAgger(config(tiers=[("analytical", 1)]), tiny_policy())
    plan = loop.plan_round()
    done = [rollout(PolicyController(loop.policy), plan.rollouts[0].config, seed=1)]
    with pytest.raises(ValueError, match=r"shape \(100, 4\)"):
        loop.complete_round(plan, done, [np.zeros((99, 4))])
    too_far = np.zeros((T, 4))
    too_far[7, 1] = 2 * STEP_BOUNDS[1]
    with pytest.raises(ValueError, match=r"\[7\] component 1"):
        loop.complete_round(plan, done, [too_far])
    assert loop.history == [] and loop.policy_version == 0


def test_until_diverged_keeps_each_rollouts_frames_to_its_first_run_of_disagreements():
    disagree = np.array([0, 1, 1, 0, 1, 1, 1, 0, 0, 1, 1, 1, 1], dtype=bool)
    rollout_ids = np.array([7] * 9 + [8] * 4)
    keep = until_diverged(disagree, rollout_ids, 3)
    assert keep.astype(int).tolist() == [1, 1, 1, 1, 1, 1, 1, 0, 0, 1, 1, 1, 0]
    assert until_diverged(disagree, rollout_ids, 4).all()


def test_label_until_diverged_leaves_out_on_policy_frames_after_the_policy_goes_wrong():
    """On an on-policy round, the frames after the policy has disagreed with the tier on
    label_until_diverged frames in a row are not learned from; a demonstration keeps all."""
    loop = HierarchicalDAgger(
        config(tiers=[("analytical", 2)], label_until_diverged=2, first_round_beta=1.0),
        tiny_policy(),
    )
    analytical = AnalyticalSupervisor()
    labels = []
    for beta in (1.0, 0.0):
        plan = loop.plan_round()
        assert plan.beta == beta
        s = plan.rollouts[0]
        done = [
            rollout(PolicyController(loop.policy), s.config, seed=s.seed, supervisor=analytical)
        ]
        given = done[0].policy_controls.copy()  # agreeing with the policy but at steps 20-22
        wrong = [20, 21, 22]  # turning a full step the other way
        given[wrong, 0] = -STEP_BOUNDS[0] * np.where(given[wrong, 0] >= 0, 1.0, -1.0)
        labels.append(loop.complete_round(plan, done, [given]))
    demo, on_policy = labels
    assert (demo.labels, demo.left_out) == (T, 0)
    assert (on_policy.labels, on_policy.left_out) == (22, T - 22)
    assert loop.dataset.ts[-1] == 21
    for bad in ({"label_until_diverged": 0}, {"divergence": 0}):
        with pytest.raises(ValidationError, match=next(iter(bad))):
            config(**bad)


def test_frames_left_out_keep_their_steps_and_a_round_with_none_kept_does_not_retrain():
    """Labels rejected in review (or frames 'I can't tell') are left out by a `kept` mask: the
    dataset keeps the other frames at their own steps; a round that keeps none is accounted for
    (paid, counted against the tier's demonstrations) but trains nothing and bumps no version."""
    loop = HierarchicalDAgger(
        config(tiers=[("analytical", 1), ("crowd", 2)], strategy="aggregate"), tiny_policy()
    )
    plan = loop.plan_round()
    done = roll_out(loop, plan)
    keep = np.ones(T, dtype=bool)
    keep[[3, 50]] = False
    with pytest.raises(ValueError, match="must be 100 booleans"):
        loop.complete_round(plan, done, [r.supervisor_controls for r in done], [keep[:-1]])
    record = loop.complete_round(plan, done, [r.supervisor_controls for r in done], [keep])
    assert (record.labels, record.left_out, record.trained) == (T - 2, 2, True)
    assert 3 not in loop.dataset.ts and 50 not in loop.dataset.ts and T - 1 in loop.dataset.ts
    weights = {k: v.clone() for k, v in loop.policy.state_dict().items()}
    size, version, spent = len(loop.dataset), loop.policy_version, loop.cumulative_cost

    plan = loop.plan_round()  # the crowd's first round: every label rejected
    done = roll_out(loop, plan)
    record = loop.complete_round(
        plan, done, [crowd_labels(r) for r in done], [np.zeros(T, dtype=bool)]
    )
    assert (record.labels, record.left_out, record.trained) == (0, T, False)
    assert record.loss is None and record.train_loss is None and record.advance is None
    assert record.policy_version == version == loop.policy_version
    assert len(loop.dataset) == size
    assert all(torch.equal(weights[k], v) for k, v in loop.policy.state_dict().items())
    assert loop.cumulative_cost == pytest.approx(spent + COST_PER_DEMO["crowd"])
    assert loop.demos_used == {"analytical": 1, "crowd": 1}
    # The state survives JSON, and a history stored before these fields existed still loads.
    state = json.loads(json.dumps(loop.state_dict()))
    for entry in state["history"]:
        del entry["left_out"], entry["trained"]
    again = HierarchicalDAgger(loop.config, tiny_policy(), loop.dataset)
    again.load_state_dict(state)
    assert [(r.left_out, r.trained) for r in again.history] == [(0, True), (0, True)]

    plan = loop.plan_round()  # the next round plans from the same policy and trains again
    assert plan.policy_version == version
    done = roll_out(loop, plan)
    record = loop.complete_round(plan, done, [crowd_labels(r) for r in done])
    assert record.trained and record.policy_version == version + 1
    assert record.advance == DEMOS_EXHAUSTED and loop.done


def test_a_run_persisted_between_rounds_continues_exactly_as_an_uninterrupted_one(tmp_path):
    settings = config(tiers=[("analytical", 1), ("crowd", 2)])
    straight = HierarchicalDAgger(settings, tiny_policy())
    drive(straight)

    loop = HierarchicalDAgger(settings, tiny_policy())
    while loop.plan_round() is not None:
        # One round per "job": run it, save everything, forget it, restore.
        plan = loop.plan_round()
        done = roll_out(loop, plan, beta=plan.beta)
        labels = [
            r.supervisor_controls if plan.tier == "analytical" else crowd_labels(r) for r in done
        ]
        loop.complete_round(plan, done, labels)
        state = json.dumps(loop.state_dict())
        loop.policy.save(tmp_path / "policy.pt", version=loop.policy_version)
        loop.dataset.save(tmp_path / "dataset.npz")
        loop = HierarchicalDAgger.restore(
            json.loads(state),
            Policy.load(tmp_path / "policy.pt"),
            LabelledDataset.load(tmp_path / "dataset.npz"),
        )

    assert [r.to_dict() for r in loop.history] == [r.to_dict() for r in straight.history]
    for a, b in zip(loop.policy.parameters(), straight.policy.parameters(), strict=True):
        assert torch.equal(a, b)


def test_finish_ends_a_run_where_it_stands():
    loop = HierarchicalDAgger(config(), tiny_policy())
    loop.finish("budget reached")
    assert loop.done and loop.plan_round() is None
    assert loop.state_dict()["stopped"] == "budget reached"


# --- roll-outs ----------------------------------------------------------------------------------


def test_stored_rollouts_are_labelled_later_exactly_as_riding_along():
    analytical = AnalyticalSupervisor()
    done = rollout(
        PolicyController(tiny_policy()),
        TEST_SET[0],
        seed=3,
        supervisor=analytical,
        keep_worlds=True,
    )
    stored = json.loads(json.dumps(done.snapshots))  # as the worker would keep them
    done.snapshots = stored
    assert np.array_equal(label_rollout(analytical, done), done.supervisor_controls)
    assert done.frames.shape == (T, 250, 250, 3) and done.frames.dtype == np.uint8
    assert np.array_equal(done.executed_controls, done.policy_controls)  # β = 0


def test_beta_one_executes_the_supervisor_and_records_the_policys_own_controls():
    analytical = AnalyticalSupervisor()
    controller = PolicyController(tiny_policy())
    mixed = rollout(controller, TEST_SET[1], seed=0, beta=1.0, supervisor=analytical)
    alone = rollout(analytical, TEST_SET[1], seed=0)
    assert np.array_equal(mixed.executed_controls, alone.executed_controls)
    assert np.array_equal(mixed.frames, alone.frames)
    assert not np.array_equal(mixed.policy_controls, mixed.executed_controls)
    half = rollout(controller, TEST_SET[1], seed=0, beta=0.5, supervisor=analytical)
    assert 20 < int(half.mixed_steps.sum()) < 80


def test_run_offline_drives_the_same_loop_to_the_end(capsys):
    policy, history = run_offline(
        config(tiers=[("analytical", 2), ("sim_crowd", 2)], epsilon=1e6),
        {"analytical": AnalyticalSupervisor(), "sim_crowd": SimCrowdSupervisor(seed=1)},
        policy=tiny_policy(),
    )
    assert [(r.tier, r.advance) for r in history] == [
        ("analytical", CONVERGED),
        ("sim_crowd", CONVERGED),
    ]
    assert "[analytical round 1]" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no supervisor given for tier 'sim_crowd'"):
        run_offline(config(tiers=[("sim_crowd", 2)]), {"analytical": AnalyticalSupervisor()})


# --- the default network's kind -----------------------------------------------------------------


def test_a_keypoint_network_runs_the_loop_on_the_robots_states(tmp_path):
    """The keypoint network reads the arm's state: each round stores the visited states beside
    the frames, the ε test is taken on them, and a saved run restores the same network."""
    torch.manual_seed(0)
    policy = build_policy("keypoint", channels=8, keypoints=4, hidden=16, pool=4)
    loop = HierarchicalDAgger(config(tiers=[("analytical", 2), ("crowd", 1)]), policy)
    plan = loop.plan_round()
    done = roll_out(loop, plan)
    labels = [r.supervisor_controls for r in done]
    states = np.concatenate([r.states for r in done])
    from backend.learning.training import mean_loss

    before = mean_loss(loop.policy, np.concatenate([r.frames for r in done]), labels[0], states)
    record = loop.complete_round(plan, done, labels)
    assert record.loss == pytest.approx(before)
    np.testing.assert_array_equal(loop.dataset.states, states.astype(np.float32))
    assert not np.array_equal(states[0], states[-1])  # the arm moved: the states differ

    loop.policy.save(tmp_path / "policy.pt", version=loop.policy_version)
    loop.dataset.save(tmp_path / "dataset.npz")
    restored = HierarchicalDAgger.restore(
        json.loads(json.dumps(loop.state_dict())),
        Policy.load(tmp_path / "policy.pt"),
        LabelledDataset.load(tmp_path / "dataset.npz"),
    )
    assert restored.policy.network == "keypoint"
    np.testing.assert_array_equal(restored.dataset.states, loop.dataset.states)
    drive(restored)
    assert [r.tier for r in restored.history] == ["analytical", "analytical", "crowd"]
    assert len(restored.dataset) == 3 * T
    assert restored.dataset.states.shape == (3 * T, 4)


def test_run_offline_resumes_a_stopped_run_from_its_saved_state(tmp_path, capsys):
    """A run stopped after its first round and resumed from the saved state, policy and dataset
    runs only the rounds left, and ends where the unstopped run ends (the experiment runner's
    resume)."""
    spec = config(tiers=[("analytical", 2), ("sim_crowd", 1)])
    supervisors = {"analytical": AnalyticalSupervisor(), "sim_crowd": SimCrowdSupervisor(seed=1)}
    whole_policy, whole = run_offline(spec, supervisors, policy=tiny_policy(), progress=False)

    saved = {}

    def stop_after_first(loop, record):
        loop.policy.save(tmp_path / "policy.pt", version=loop.policy_version)
        loop.dataset.save(tmp_path / "dataset.npz")
        saved["state"] = json.loads(json.dumps(loop.state_dict()))
        loop.finish("stopped")

    run_offline(spec, supervisors, policy=tiny_policy(), progress=False, on_round=stop_after_first)
    rounds = []
    policy, history = run_offline(
        spec,
        {"analytical": AnalyticalSupervisor(), "sim_crowd": SimCrowdSupervisor(seed=1)},
        policy=Policy.load(tmp_path / "policy.pt"),
        dataset=LabelledDataset.load(tmp_path / "dataset.npz"),
        state={**saved["state"], "stopped": None},
        progress=False,
        on_round=lambda loop, record: rounds.append(record.global_round),
    )
    assert rounds == [2, 3]
    assert [r.to_dict() for r in history] == [r.to_dict() for r in whole]
    for a, b in zip(policy.state_dict().values(), whole_policy.state_dict().values(), strict=True):
        assert torch.equal(a, b)
