"""Labels per state: the gate's threshold from a target rate, the router's choice of tier, the
difference models' thresholds and error rates, and per-state runs through the DAgger loop —
what they buy, what they are charged, and that a stopped one resumes as if never stopped."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from pydantic import ValidationError

from backend.learning.dagger import run_offline
from backend.learning.dataset import LabelledDataset
from backend.learning.frame_classifier import (
    FrameClassifier,
    error_rates,
    threshold_for_misses,
)
from backend.learning.policy import Policy
from backend.learning.routing import (
    NOT_LABELLED,
    Gate,
    PerStateSupervisor,
    RiskModel,
    Router,
    StepRecord,
    ensemble_spread,
    gate_threshold,
)
from backend.learning.spec import RunSpec
from backend.sim.limits import T
from backend.supervisors.agreement import HUMAN_COMPONENTS
from backend.supervisors.tiers import COST_PER_DEMO

FAST = {"min_iterations": 3, "max_iterations": 3, "batch_size": 16, "clutter": (1, 3)}


def spec(**overrides) -> RunSpec:
    """A cheap per-state run: sim_crowd on top, analytical routed beneath it."""
    settings = {
        "name": "per-state",
        "tiers": [{"tier": "sim_crowd", "demos": 4}],
        "routes": ["analytical"],
        "overlap_rollouts": 1,
        "audit_rate": 0.2,
        "rollouts_per_round": 2,
        "epsilon": 0.0,
        "beta": 0.9,
        "seed": 7,
        **FAST,
    }
    settings.update(overrides)
    return RunSpec(**settings)


# --- thresholds and error rates ------------------------------------------------------------------


def test_the_threshold_misses_at_most_the_allowed_share_of_held_out_disagreements():
    p = np.array([0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.15, 0.25])
    yes = np.array([1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0], dtype=bool)
    t = threshold_for_misses(p, yes, 0.1)  # 1 of the 10 positives may fall below
    assert t == pytest.approx(0.1)
    rates = error_rates(p, yes, t)
    assert rates["misses"] == 1 and rates["miss_rate"] == pytest.approx(0.1)
    assert rates["false_alarms"] == 2 and rates["false_alarm_rate"] == pytest.approx(1.0)
    assert threshold_for_misses(p, yes, 0.0) == pytest.approx(0.05)  # miss none
    # Nothing to go by: every state counts as a disagreement (routed up, never guessed down).
    assert threshold_for_misses(p, np.zeros(12, dtype=bool), 0.1) == 0.0
    # Nine positives cannot show a 10% miss rate: the same.
    assert threshold_for_misses(p[1:], yes[1:], 0.1) == 0.0


def test_a_confident_threshold_misses_too_much_only_rarely_on_new_states():
    # Ten positives cannot bound a 10% miss rate with 95% confidence (0.9**10 = 0.35): all up.
    p = np.linspace(0.05, 0.95, 10)
    assert threshold_for_misses(p, np.ones(10, dtype=bool), 0.1, confidence=0.95) == 0.0
    # 100 positives: P(Binomial(100, 0.1) <= 4) = 0.024 <= 0.05 < P(<= 5) = 0.058, so the 5th
    # lowest (4 below it), where the point quantile lets 10 fall below.
    p = np.arange(1, 101) / 100
    yes = np.ones(100, dtype=bool)
    assert threshold_for_misses(p, yes, 0.1, confidence=0.95) == pytest.approx(0.05)
    assert threshold_for_misses(p, yes, 0.1) == pytest.approx(0.11)
    # Drawn from one distribution, new positives below the confident threshold: at most 10% in
    # all but about 5% of the samples (the point quantile: in about half).
    rng = np.random.default_rng(0)
    over = {None: 0, 0.95: 0}
    for _ in range(400):
        held, new = rng.random(60), rng.random(4000)
        for confidence in over:
            t = threshold_for_misses(held, np.ones(60, dtype=bool), 0.1, confidence)
            over[confidence] += np.mean(new < t) > 0.1
    assert over[0.95] / 400 < 0.08 and over[None] / 400 > 0.3


def test_the_round_s_audits_retune_the_thresholds_toward_few_misses_on_its_states():
    router = Router(["analytical", "sim_crowd"], [HUMAN_COMPONENTS], eps=0.01, max_miss=0.1, seed=0)
    # Disagreements the models rate low (the policy's states moved away from the sample's):
    p = np.concatenate([np.linspace(0.05, 0.3, 20), np.full(20, 0.5)])[:, None]
    differ = np.concatenate([np.ones(20, dtype=bool), np.zeros(20, dtype=bool)])[:, None]
    router.thresholds = [0.6]
    router.retune(p, differ)
    assert router.thresholds[0] == pytest.approx(p[2, 0])  # 2 of the 20 may be missed
    tuned = router.tuned[0]
    assert tuned["tuned_on"] == 40 and tuned["misses"] == 2 and tuned["false_alarms"] == 20
    router.retune(p[:5], differ[:5])  # five disagreements: too few to trust, all go up
    assert router.thresholds[0] == 0.0


def test_the_gate_threshold_leaves_the_target_share_of_states_above_it():
    spread = np.linspace(0.0, 1.0, 101)
    t = gate_threshold(spread, 0.3)
    assert np.mean(spread > t) == pytest.approx(0.3, abs=0.011)
    assert gate_threshold(np.zeros(0), 0.3) == 0.0


def test_a_state_goes_to_the_cheapest_tier_from_which_every_pair_up_is_predicted_to_agree():
    router = Router(
        ["analytical", "sim_crowd", "sim_expert"],
        [HUMAN_COMPONENTS, HUMAN_COMPONENTS],
        eps=0.01,
        max_miss=0.1,
        seed=0,
    )
    router.thresholds = [0.5, 0.4]
    p = np.array(
        [
            [0.1, 0.1],  # both agree: analytical
            [0.9, 0.1],  # analytical differs from the crowd: the crowd
            [0.1, 0.9],  # the crowd differs from the expert: the expert, whatever is below
            [0.5, 0.39],  # at the threshold counts as differing
        ]
    )
    tier, confidence = router.route(p)
    assert tier.tolist() == [0, 1, 2, 1]
    assert confidence == pytest.approx([0.9 * 0.9, 0.9, 1.0, 0.61])


def test_tiers_differ_where_their_labels_are_apart_on_the_compared_components():
    router = Router(["analytical", "sim_crowd"], [HUMAN_COMPONENTS], eps=0.01, max_miss=0.1, seed=0)
    same = np.zeros((2, 4))
    gripper_only = np.array([[0, 0, 0.005, 0], [0, 0, -0.005, 0]])  # not compared
    rotation = np.array([[0.0, 0, 0, 0], [0.2, 0, 0, 0]])
    labels = np.stack([same, gripper_only, rotation])
    assert router.differ(labels)[:, 0].tolist() == [False, False, True]
    assert router.differs_from_top(labels, np.zeros(3, dtype=int)).tolist() == [
        False,
        False,
        True,
    ]


def test_a_difference_model_learns_a_rule_of_the_state_it_is_shown(frames_and_states):
    frames, states = frames_and_states
    yes = states[:, 1] > np.median(states[:, 1])  # arm extension: the network reads it
    data = LabelledDataset()
    data.add(frames, np.zeros((len(frames), 4)), states=states, tier="sim_expert")
    model = FrameClassifier(seed=0)
    model.fit(data, yes, min_iterations=150, max_iterations=150)
    p = model.probabilities(frames, states)
    assert p.shape == (len(frames),) and np.all((p >= 0) & (p <= 1))
    assert p[yes].mean() > p[~yes].mean() + 0.2


@pytest.fixture(scope="module")
def frames_and_states():
    from backend.learning.rollouts import rollout
    from backend.sim.scenes import TEST_SET
    from backend.supervisors.sim_crowd import SimCrowdSupervisor

    crowd = SimCrowdSupervisor()
    done = rollout(crowd, TEST_SET[0], seed=3)
    return done.frames[::2], done.states[::2]


# --- the run specification -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            {"tiers": [{"tier": "analytical", "demos": 2}, {"tier": "sim_crowd", "demos": 2}]},
            "one-tier run",
        ),
        ({"routes": ["sim_expert"]}, "cheaper than the run's tier"),
        ({"routes": ["sim_crowd"]}, "distinct tiers"),
        ({"gate_rate": 0.3}, "members >= 2"),
        ({"gate_rate": 0.3, "members": 3, "network": "paper"}, "keypoint"),
        ({"audit_rate": 1.5}, "audit_rate"),
    ],
)
def test_per_state_settings_that_cannot_run_are_refused_naming_the_field(overrides, message):
    with pytest.raises(ValidationError, match=message):
        spec(**overrides)


# --- per-state runs through the loop -------------------------------------------------------------


def test_a_routed_gated_run_buys_the_overlap_from_every_tier_then_only_what_it_routes():
    run = spec(gate_rate=0.4, members=2, risk_rate=0.2)
    policy, history = run_offline(run, progress=False)
    first, second = history
    price = {t: COST_PER_DEMO[t] / T for t in ("analytical", "sim_crowd")}
    for record in history:
        assert record.cost == pytest.approx(sum(n * price[t] for t, n in record.bought.items()))
    # Round 1: demonstrations (no gate); its first roll-out, the overlap, bought from both.
    assert first.labels == 2 * T and first.routing["gate_threshold"] == [None, None]
    assert first.routing["risk_threshold"] == [None, None]
    assert first.bought["analytical"] >= T and first.bought["sim_crowd"] >= T
    assert first.routing["labelled"] == 2 * T
    # Round 2 is gated: about 40% of the states it visits get a label, the rest none at all.
    gated = second.routing["labelled"]
    assert 0 < gated < second.routing["visited"] == 2 * T
    assert second.labels == gated
    assert sum(second.routing["labelled_by"].values()) == gated
    assert second.bought["sim_crowd"] + second.bought["analytical"] >= gated
    assert second.dataset_size == first.dataset_size + gated
    assert {p["pair"] for p in second.routing["tuned"]} == {"analytical->sim_crowd"}
    json.dumps([r.to_dict() for r in history])  # the records are plain JSON


def test_a_routed_run_keeps_each_label_with_the_tier_that_gave_it(tmp_path):
    checkpoints = tmp_path / "checkpoints"
    run = spec(risk_rate=0.3)
    seen = {}

    def on_round(loop, record):
        seen[record.global_round] = loop.dataset.tiers.copy()
        folder = checkpoints / f"after-{record.global_round}"
        folder.mkdir(parents=True)
        loop.policy.save(folder / "policy.pt", version=loop.policy_version)
        loop.dataset.save(folder / "dataset.npz")
        loop.router.save(folder)
        loop.risk.save(folder)
        (folder / "state.json").write_text(json.dumps(loop.state_dict()))

    _, history = run_offline(run, progress=False, on_round=on_round)
    by = history[-1].routing["labelled_by"]
    tiers = seen[2][-history[-1].labels :]
    assert (tiers == "analytical").sum() == by["analytical"]
    assert (tiers == "sim_crowd").sum() == by["sim_crowd"]

    # Stopped after round 1 and resumed from its checkpoint: round 2 as if never stopped.
    folder = checkpoints / "after-1"
    resumed_dir = tmp_path / "resumed"
    shutil.copytree(folder, resumed_dir)
    _, again = run_offline(
        run,
        policy=Policy.load(resumed_dir / "policy.pt"),
        dataset=LabelledDataset.load(resumed_dir / "dataset.npz"),
        state=json.loads((resumed_dir / "state.json").read_text()),
        routing_sample=resumed_dir,
        progress=False,
    )
    assert [r.to_dict() for r in again] == [r.to_dict() for r in history]


def test_the_gate_reads_novelty_from_the_ensemble_members(frames_and_states):
    frames, states = frames_and_states
    policy = RunSpec(
        name="g", tiers=[{"tier": "sim_expert", "demos": 1}], members=3
    ).initial_policy()
    spread = ensemble_spread(policy, frames, states)
    assert spread.shape == (len(frames),) and np.all(spread >= 0)
    one = RunSpec(name="g", tiers=[{"tier": "sim_expert", "demos": 1}]).initial_policy()
    assert np.all(ensemble_spread(one, frames, states) == 0)  # one member: no spread


class _Fixed:
    """A risk model that says the same of every state."""

    def __init__(self, p: float) -> None:
        self.p = p

    def probabilities(self, frames, states):
        return np.full(len(frames), self.p)


@pytest.mark.parametrize(("risk", "labelled"), [(0.7, T), (0.3, 0)])
def test_the_risk_signal_labels_the_states_it_rates_above_its_threshold(risk, labelled):
    from backend.learning.policy import PolicyController
    from backend.learning.rollouts import rollout
    from backend.sim.scenes import TEST_SET
    from backend.supervisors.sim_crowd import SimCrowdSupervisor

    policy = spec().initial_policy()
    rider = PerStateSupervisor(
        [SimCrowdSupervisor()], policy, None, risk_model=_Fixed(risk), audit_rate=0.0, overlap=False
    )
    rollout(PolicyController(policy), TEST_SET[1], seed=2, supervisor=rider)
    steps = Gate(risk=0.5).applied(rider.episode())
    assert sum(s.chosen != NOT_LABELLED for s in steps) == labelled
    assert all(s.risk == risk and s.spread is None for s in steps)


def test_the_gate_sets_its_thresholds_from_target_rates_over_the_states_given():
    rng = np.random.default_rng(0)
    labels = np.zeros((1, 4))
    steps = [
        StepRecord(0, 0, True, 1.0, labels, spread=float(a), risk=float(b))
        for a, b in rng.random((1000, 2))
    ]
    gate = Gate.from_rates(steps, gate_rate=0.2, risk_rate=0.1)
    kept = gate.applied(steps)
    novel = sum(s.spread > gate.novelty for s in steps)
    risky = sum(s.risk > gate.risk for s in steps)
    assert (novel, risky) == (200, 100)
    out = [s for s in kept if s.chosen == NOT_LABELLED]
    assert max(novel, risky) <= len(steps) - len(out) <= novel + risky
    assert all(s.routed == NOT_LABELLED and not s.audited for s in out)
    # a rate whose signal was not measured gates nothing; with neither, every state is labelled
    unmeasured = [StepRecord(0, 0, False, 1.0, labels)] * 3
    assert Gate.from_rates(unmeasured, 0.2, 0.1) == Gate()
    assert all(a is b for a, b in zip(Gate().applied(unmeasured), unmeasured, strict=True))


def test_the_risk_model_learns_only_once_it_has_seen_both_endings(frames_and_states):
    frames, states = frames_and_states
    risk = RiskModel(seed=0, training={"min_iterations": 3, "max_iterations": 3})
    risk.add(0, frames, states, outcome=2)
    risk.fit(1)
    assert risk.model is None  # no failure yet: no risk signal, the gate labels by novelty
    risk.add(1, frames[::-1], states[::-1], outcome=0)
    risk.fit(1)
    assert risk.model is not None
    assert len(risk.sample) == 2 * len(range(0, len(frames), 4)) == len(risk.failed)
    p = risk.model.probabilities(frames, states)
    assert p.shape == (len(frames),) and np.all((p >= 0) & (p <= 1))
