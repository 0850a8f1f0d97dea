"""Labels per state: which visited states need a label (gating), and which tier gives it (routing).

The paper moves a whole run up the ladder of tiers; tiers disagree only on some states, and many
states need no label at all. Two settings of a run (RunSpec) act per state instead:

- **Gating** (`gate_rate`): in the on-policy rounds a state is labelled only where the policy is
  unsure of it, measured by the spread of its ensemble's members (`ensemble_spread`: a keypoint
  network of `members` >= 2, each initialised apart; novelty as in ThriftyDAgger, Hoque et al.
  2021). `risk_rate` adds the second signal: a RiskModel, learnt from the run's own roll-outs and
  how each ended, estimates P(this episode ends in outcome 0) from the frame. A state is labelled
  where either signal is above its threshold, and each threshold is set from a target rate: the
  value above which that share of the states the round has visited lie. The gate chooses once a
  roll-out is over, as a person labels a recorded roll-out, so its thresholds count the
  roll-out's own states and a round's rate keeps near its target from its first roll-out on
  (thresholds carried over from the last round's states, under the policy newly trained on them,
  labelled most of a round's first roll-out).
- **Routing** (`routes`): a one-tier run names cheaper tiers beneath its own (the *top* tier).
  For each pair of neighbouring tiers a difference model (frame_classifier.FrameClassifier)
  predicts whether the cheaper one's label would differ from the dearer one's by more than ε̃
  here; a state goes to the cheapest tier from which every pair up to the top is predicted to
  agree. The models learn from an overlap sample labelled by every tier (bought at every tier's
  price): the run's first `overlap_rollouts` roll-outs, then a random `audit_rate` of the routed
  states. Each audited state is first scored by the models as they stand, so the miss rate is
  measured on states they have not seen; thresholds are tuned to miss at most `max_miss` of the
  disagreements on held-out roll-outs of the sample and, after each roll-out, on the round's
  audits so far too (the states the policy visits now, which the sample's older ones may not
  resemble). Fewer than 1 / `max_miss` disagreements to tune on send every state to the top.
  With `miss_confidence` the threshold is one whose miss rate on new states stays within
  `max_miss` with that probability (frame_classifier.threshold_for_misses): a point quantile
  of the few held-out disagreements misses far more than `max_miss` about half the time.

`PerStateSupervisor` rides along in a roll-out in place of the round's tier: it measures the
gate's signals and routes step by step, so that β-mixing executes the label of the tier the state
was routed to; `Gate.applied` then drops the labels the gate does not buy. Every
simulated tier is asked at every step (their look-ahead and noise then evolve as in a
demonstration); only the labels a state was routed to (or audited by) are bought and used.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from backend.learning import preprocess
from backend.learning.dataset import LabelledDataset
from backend.learning.frame_classifier import (
    FrameClassifier,
    decision_errors,
    error_rates,
    threshold_for_misses,
)
from backend.learning.policy import KeypointPolicy, Policy
from backend.learning.rollouts import Controller, checked_control
from backend.sim.limits import denormalise_action
from backend.sim.seeds import derive_seed
from backend.supervisors.agreement import ALL_COMPONENTS, control_distances
from backend.supervisors.base import Observation, as_label, corrected_components
from backend.supervisors.evaluate import reset_for_episode

AUDIT_STREAM = 0xA0D17  # the audit draws' random stream, apart from the tiers' own
HELD_OUT_EVERY = 4  # every 4th roll-out of the sample tunes the thresholds instead of training
RISK_EVERY = 4  # the risk model learns from every 4th frame of each roll-out
RISK_STREAM = 0x815C
NOT_LABELLED = -1


# --- gating ------------------------------------------------------------------------------------


@torch.no_grad()
def members_controls(policy: KeypointPolicy, frames: np.ndarray, states: np.ndarray) -> np.ndarray:
    """(N, M, 4) normalised controls of each member of a keypoint ensemble, for uint8 frames."""
    counts = preprocess.pool_binary(preprocess.binarise(frames), policy.architecture.pool)
    feats = preprocess.state_features(np.asarray(states, dtype=np.float64).reshape(-1, 4))
    x = policy.pooled_input(counts)
    return policy.forward_members(x, feats.to(policy.device)).double().cpu().numpy()


def spread_of(members: np.ndarray) -> np.ndarray:
    """(N,) novelty: the members' variance about their mean, averaged over the components."""
    return members.var(axis=1).mean(axis=1)


def ensemble_spread(
    policy: KeypointPolicy, frames: np.ndarray, states: np.ndarray, batch: int = 200
) -> np.ndarray:
    """(N,) novelty of each state to the policy: how far its members disagree there."""
    out = [
        spread_of(members_controls(policy, frames[s : s + batch], states[s : s + batch]))
        for s in range(0, len(frames), batch)
    ]
    return np.concatenate(out) if out else np.zeros(0)


def gate_threshold(values: np.ndarray, rate: float) -> float:
    """The value (spread, risk) above which `rate` of these states lie: a target rate's
    threshold."""
    if values.size == 0:
        return 0.0
    return float(np.quantile(values, 1.0 - rate))


class RiskModel:
    """P(this roll-out ends in outcome 0 | frame, state), learnt from the run's own roll-outs:
    every RISK_EVERY-th frame of each, answered by how its roll-out ended. The risk signal of the
    gate (ThriftyDAgger's second one, there a learned Q-value)."""

    def __init__(self, seed: int, training: dict[str, Any] | None = None) -> None:
        self.seed = seed
        self.training = dict(training or {})
        self.sample = LabelledDataset()
        self.failed = np.zeros(0, dtype=bool)
        self.model: FrameClassifier | None = None

    def add(self, rollout_id: int, frames: np.ndarray, states: np.ndarray, outcome: int) -> None:
        at = np.arange(0, len(frames), RISK_EVERY)
        self.sample.add(
            frames[at],
            np.zeros((at.size, 4)),
            states=states[at],
            tier="sim_expert",  # a required column; these rows carry no label
            rollout_id=np.full(at.size, rollout_id),
            t=at,
        )
        self.failed = np.concatenate([self.failed, np.full(at.size, outcome == 0)])

    def fit(self, round_seed: int) -> None:
        """Refit on the sample; no model (no risk signal) until it holds both endings."""
        self.model = None
        if self.failed.any() and not self.failed.all():
            self.model = FrameClassifier(derive_seed(self.seed, round_seed, RISK_STREAM))
            self.model.fit(self.sample, self.failed, **self.training)

    def save(self, folder: Path) -> None:
        self.sample.save(folder / "risk-sample.npz")
        np.save(folder / "risk-failed.npy", self.failed)

    def load(self, folder: Path, round_seed: int) -> None:
        self.sample = LabelledDataset.load(folder / "risk-sample.npz")
        self.failed = np.load(folder / "risk-failed.npy")
        self.fit(round_seed)


@dataclass(frozen=True)
class Gate:
    """Which states of an on-policy roll-out get a label: novel ones (the ensemble's spread
    above `novelty`) or risky ones (the risk model's P(outcome 0) above `risk`). A signal whose
    threshold is None does not gate; with neither, every state is labelled."""

    novelty: float | None = None
    risk: float | None = None

    @classmethod
    def from_rates(
        cls, steps: Sequence[StepRecord], gate_rate: float | None, risk_rate: float | None
    ) -> Gate:
        """Thresholds above which about these shares of `steps` lie (those measured: a rate
        without its signal gates nothing)."""
        spreads = np.array([s.spread for s in steps if s.spread is not None])
        risks = np.array([s.risk for s in steps if s.risk is not None])
        return cls.from_values(spreads, risks, gate_rate, risk_rate)

    @classmethod
    def from_values(
        cls,
        spreads: np.ndarray,
        risks: np.ndarray,
        gate_rate: float | None,
        risk_rate: float | None,
    ) -> Gate:
        """The same from the measured signals themselves."""
        return cls(
            novelty=gate_threshold(spreads, gate_rate) if gate_rate and spreads.size else None,
            risk=gate_threshold(risks, risk_rate) if risk_rate and risks.size else None,
        )

    @property
    def active(self) -> bool:
        return self.novelty is not None or self.risk is not None

    def passes(self, step: StepRecord) -> bool:
        novel = self.novelty is not None and step.spread is not None and step.spread > self.novelty
        risky = self.risk is not None and step.risk is not None and step.risk > self.risk
        return novel or risky or not self.active

    def applied(self, steps: Sequence[StepRecord]) -> list[StepRecord]:
        """The roll-out's records with the states the gate leaves out unlabelled (nor audited:
        nothing is bought for them)."""
        return [
            s
            if self.passes(s)
            else replace(s, chosen=NOT_LABELLED, routed=NOT_LABELLED, audited=False)
            for s in steps
        ]


# --- routing ------------------------------------------------------------------------------------


class Router:
    """Difference models for a chain of tiers (cheapest first, the top tier last) and the overlap
    sample they learn from: frames labelled by every tier of the chain."""

    confidence: float | None = None  # also what a router pickled before it had one reads

    def __init__(
        self,
        chain: Sequence[str],
        compared: Sequence[Sequence[int]],
        *,
        eps: float,
        max_miss: float,
        seed: int,
        training: dict[str, Any] | None = None,
        confidence: float | None = None,
    ) -> None:
        """training: FrameClassifier.fit's epochs and iteration bounds (default its own);
        confidence: threshold_for_misses's (None: the held-out states' point quantile)."""
        if len(chain) < 2 or len(compared) != len(chain) - 1:
            raise ValueError("a router needs two tiers or more and one comparison per pair")
        self.chain = tuple(chain)
        self.compared = tuple(tuple(c) for c in compared)
        self.eps, self.max_miss, self.seed = eps, max_miss, seed
        self.confidence = confidence
        self.training = dict(training or {})
        self.sample = LabelledDataset()  # the frames; its labels are the top tier's
        self.labels = np.zeros((0, len(chain), 4))  # every chain tier's label, physical
        self.models: list[FrameClassifier | None] = [None] * (len(chain) - 1)
        self.thresholds = [0.0] * (len(chain) - 1)
        # each pair's held-out predictions and answers, which its threshold is tuned on
        self._held: list[tuple[np.ndarray, np.ndarray]] = [
            (np.zeros(0), np.zeros(0, dtype=bool)) for _ in self.models
        ]
        self.tuned: list[dict[str, Any]] = [{} for _ in self.models]  # held-out error rates

    @property
    def top(self) -> int:
        return len(self.chain) - 1

    def differ(self, labels: np.ndarray) -> np.ndarray:
        """(N, pairs) bool: does each pair's cheaper label differ from the dearer one's by > ε̃?"""
        return np.stack(
            [
                control_distances(labels[:, j], labels[:, j + 1], self.compared[j]) > self.eps
                for j in range(self.top)
            ],
            axis=1,
        )

    def differs_from_top(self, labels: np.ndarray, tier: np.ndarray) -> np.ndarray:
        """(N,) bool: does tier[k]'s label of state k differ from the top tier's by > ε̃? (The
        top tier's comparison: the components it corrects.)"""
        rows = np.arange(len(labels))
        return control_distances(labels[rows, tier], labels[:, -1], self.compared[-1]) > self.eps

    def add(
        self,
        frames: np.ndarray,
        states: np.ndarray,
        labels: np.ndarray,
        rollout_ids: np.ndarray,
        ts: np.ndarray,
    ) -> None:
        """States labelled by every tier of the chain: (N, chain, 4) physical labels."""
        if len(frames) == 0:
            return
        self.sample.add(
            frames, labels[:, -1], states=states, tier=self.chain[-1], rollout_id=rollout_ids, t=ts
        )
        self.labels = np.concatenate([self.labels, labels])

    def fit(self, round_seed: int) -> None:
        """(Re)train every pair's model on the sample; thresholds from its held-out roll-outs
        (every HELD_OUT_EVERY-th, else the newest). From one roll-out alone nothing can be
        held out: the models learn from it, and every state still goes to the top tier."""
        if len(self.sample) == 0:
            return
        differ = self.differ(self.labels)
        ids = self.sample.rollout_ids
        held = ids % HELD_OUT_EVERY == HELD_OUT_EVERY - 1
        if held.all() or not held.any():
            held = ids == ids.max()
        train_rows = ~held if not held.all() else held
        for j in range(self.top):
            model = FrameClassifier(derive_seed(self.seed, round_seed, j))
            model.fit(self.sample.subset(train_rows), differ[train_rows, j], **self.training)
            self.models[j] = model
            if held.all():
                self._held[j] = (np.zeros(0), np.zeros(0, dtype=bool))
            else:
                self._held[j] = (model.probabilities(self.sample.subset(held)), differ[held, j])
            self._tune(j)

    def retune(self, p_differ: np.ndarray, differ: np.ndarray) -> None:
        """Thresholds from the held-out roll-outs and these states besides: (N, pairs) the
        models' predictions made before the states were learnt from, and whether each pair
        differed there (a round's audits: the states the policy visits now)."""
        for j in range(self.top):
            self._tune(j, p_differ[:, j], differ[:, j])

    def _tune(
        self, j: int, p_more: np.ndarray | None = None, yes_more: np.ndarray | None = None
    ) -> None:
        p, yes = self._held[j]
        if p_more is not None and yes_more is not None:
            p, yes = np.concatenate([p, p_more]), np.concatenate([yes, yes_more])
        self.thresholds[j] = threshold_for_misses(p, yes, self.max_miss, self.confidence)
        self.tuned[j] = {
            "pair": f"{self.chain[j]}->{self.chain[j + 1]}",
            "sample": int(len(self.sample)),
            "disagreement": float(self.differ(self.labels)[:, j].mean())
            if len(self.labels)
            else 0.0,
            "tuned_on": int(len(p)),
            "threshold": self.thresholds[j],
            **error_rates(p, yes, self.thresholds[j]),
        }

    @property
    def ready(self) -> bool:
        return all(m is not None for m in self.models)

    def disagreement_probabilities(self, frames: np.ndarray, states: np.ndarray) -> np.ndarray:
        """(N, pairs) each pair's predicted probability of differing."""
        return np.stack(
            [m.probabilities(frames, states) for m in self.models],
            axis=1,  # type: ignore[union-attr]
        )

    def route(self, p_differ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per state, the cheapest chain index from which every pair up to the top is predicted
        to agree, and the predicted probability that its label agrees with the top's."""
        n = p_differ.shape[0]
        tier = np.full(n, self.top)
        confidence = np.ones(n)
        open_ = np.ones(n, dtype=bool)  # still agreeing on every pair above
        for j in range(self.top - 1, -1, -1):
            open_ &= p_differ[:, j] < self.thresholds[j]
            tier[open_] = j
            confidence[open_] *= 1.0 - p_differ[open_, j]
        return tier, confidence

    # -- persistence (the overlap sample; the models are refitted from it) -----------------------

    def save(self, folder: Path) -> None:
        self.sample.save(folder / "routing-sample.npz")
        np.save(folder / "routing-labels.npy", self.labels)

    def load(self, folder: Path, round_seed: int) -> None:
        self.sample = LabelledDataset.load(folder / "routing-sample.npz")
        self.labels = np.load(folder / "routing-labels.npy")
        self.fit(round_seed)


# --- riding along -------------------------------------------------------------------------------


@dataclass
class StepRecord:
    chosen: int  # chain index whose label the state got; NOT_LABELLED where the gate said no
    routed: int  # where the router sent it (NOT_LABELLED: gated out; the top before a model)
    audited: bool  # labelled by every tier (the overlap roll-outs, the audit draws)
    confidence: float
    # (chain, 4) every tier's label (each asked; only `chosen`'s is used); None where the
    # labels come later (a recorded roll-out routed in the worker: decide_recorded)
    labels: np.ndarray | None = None
    spread: float | None = None  # the ensemble's spread, where the gate measures novelty
    risk: float | None = None  # the risk model's P(outcome 0), where it was asked
    p_differ: np.ndarray | None = None  # each pair's predicted P(differ), where a model was asked
    said_differ: np.ndarray | None = None  # each pair's decision then (p_differ >= threshold)


class PerStateSupervisor:
    """A roll-out's supervisor that labels per state: it measures the gate's signals and routes
    each state to the cheapest tier predicted to agree with the top one (module doc).
    `episode()` gives the last roll-out's per-step records, for a Gate to choose from."""

    corrects = ALL_COMPONENTS  # its labels are already each tier's as_label

    def __init__(
        self,
        tiers: Sequence[Controller],
        policy: Policy,
        router: Router | None,
        *,
        novelty: bool = False,
        risk_model: FrameClassifier | None = None,
        audit_rate: float,
        overlap: bool,
    ) -> None:
        self.tiers = list(tiers)
        self.policy = policy
        self.router = router
        self.novelty = novelty  # measure the ensemble's spread (the policy acts by its median)
        self.risk_model = risk_model
        self.audit_rate = audit_rate
        self.overlap = overlap  # every state labelled by every tier
        self.tier = getattr(self.tiers[-1], "tier", "supervisor")
        corrected = corrected_components(self.tiers[-1])
        self._left_alone = [c for c in ALL_COMPONENTS if c not in corrected]
        self.cost_per_demo = 0.0
        self._steps: list[StepRecord] = []
        self._rng = np.random.default_rng(AUDIT_STREAM)

    def reset(self, seed: int) -> None:
        for tier in self.tiers:
            reset_for_episode(tier, seed)
        self._rng = np.random.default_rng([int(seed), AUDIT_STREAM])
        self._steps = []

    def control(self, obs: Observation) -> np.ndarray:
        frame, state = obs.frame, np.asarray(obs.state, dtype=np.float64)
        spread, risk = None, None
        if self.novelty:
            members = members_controls(self.policy, frame[None], state[None])  # (1, M, 4)
            spread = float(spread_of(members)[0])
            own = denormalise_action(np.median(members[0], axis=0))
        else:
            own = self.policy.act(frame, state)
        if self.risk_model is not None:
            risk = float(self.risk_model.probabilities(frame[None], state[None])[0])
        labels = np.stack(
            [
                as_label(
                    tier,
                    checked_control(
                        tier.control(Observation(state.copy(), frame, world=obs.world)),
                        f"tier {getattr(tier, 'tier', '?')}",
                    ),
                    own,
                )
                for tier in self.tiers
            ]
        )
        # A cheaper tier's label stands in for the top tier's: on what the top tier leaves as
        # the policy's own (the people's gripper), it is the policy's own too.
        labels[:-1, self._left_alone] = own[self._left_alone]
        top = len(self.tiers) - 1
        routed, confidence, p, said = top, 1.0, None, None
        if self.router is not None and self.router.ready:
            p = self.router.disagreement_probabilities(frame[None], state[None])
            tiers, confidences = self.router.route(p)
            routed, confidence, p = int(tiers[0]), float(confidences[0]), p[0]
            said = p >= np.array(self.router.thresholds)
        audited = self.router is not None and (
            self.overlap or bool(self._rng.random() < self.audit_rate)
        )
        chosen = top if audited or self.overlap else routed
        self._steps.append(
            StepRecord(chosen, routed, audited, confidence, labels, spread, risk, p, said)
        )
        return labels[chosen]

    def episode(self) -> list[StepRecord]:
        return list(self._steps)


def decide_recorded(
    policy: Policy,
    router: Router | None,
    frames: np.ndarray,
    states: np.ndarray,
    *,
    seed: int,
    novelty: bool,
    risk_model: FrameClassifier | None,
    audit_rate: float,
    overlap: bool,
) -> list[StepRecord]:
    """A recorded roll-out's states measured and routed at once, as PerStateSupervisor does step
    by step (the same audit draws for the same seed), without asking any tier: the worker routes
    a stored roll-out, and the tiers label what they were sent afterwards (people in a browser).
    The records' labels are None; a Gate then chooses from them."""
    n = len(frames)
    spread = ensemble_spread(policy, frames, states) if novelty else None  # type: ignore[arg-type]
    risk = risk_model.probabilities(frames, states) if risk_model is not None else None
    top = len(router.chain) - 1 if router is not None else 0
    routed, confidence = np.full(n, top), np.ones(n)
    p = said = None
    if router is not None and router.ready and n:
        p = router.disagreement_probabilities(frames, states)
        routed, confidence = router.route(p)
        said = p >= np.array(router.thresholds)
    rng = np.random.default_rng([int(seed), AUDIT_STREAM])
    audited = np.zeros(n, dtype=bool)
    if router is not None:
        audited = np.ones(n, dtype=bool) if overlap else rng.random(n) < audit_rate
    return [
        StepRecord(
            chosen=top if audited[t] or overlap else int(routed[t]),
            routed=int(routed[t]),
            audited=bool(audited[t]),
            confidence=float(confidence[t]),
            spread=None if spread is None else float(spread[t]),
            risk=None if risk is None else float(risk[t]),
            p_differ=None if p is None else p[t],
            said_differ=None if said is None else said[t],
        )
        for t in range(n)
    ]


# --- what a round did ---------------------------------------------------------------------------


def round_summary(
    router: Router | None,
    chain: Sequence[str],
    steps: Sequence[StepRecord],
    gates: Sequence[Gate | None],
) -> dict[str, Any]:
    """What a per-state round's gate and router did, and the routing's errors measured on the
    audited states (scored by the models before those states joined their sample)."""
    chosen = np.array([s.chosen for s in steps])
    summary: dict[str, Any] = {
        "visited": len(steps),
        "labelled": int((chosen != NOT_LABELLED).sum()),
        # each roll-out's thresholds (from the round's states up to and with its own)
        "gate_threshold": [g.novelty if g is not None else None for g in gates],
        "risk_threshold": [g.risk if g is not None else None for g in gates],
        "labelled_by": {t: int((chosen == c).sum()) for c, t in enumerate(chain)},
    }
    if router is None:
        return summary
    routed = np.array([s.routed for s in steps])
    summary["routed_to"] = {t: int((routed == c).sum()) for c, t in enumerate(chain)}
    scored = [s for s in steps if s.audited and s.p_differ is not None]
    summary["audited"] = int(sum(s.audited for s in steps))
    summary["scored_audits"] = len(scored)
    if scored:
        all_labels = np.stack([s.labels for s in scored])
        said = np.stack([s.said_differ for s in scored])
        differ = router.differ(all_labels)
        summary["pairs"] = [  # the decisions as made, under the thresholds of their time
            {"pair": f"{chain[j]}->{chain[j + 1]}", **decision_errors(said[:, j], differ[:, j])}
            for j in range(router.top)
        ]
        cheaper = np.array([s.routed < router.top for s in scored])
        wrong = router.differs_from_top(all_labels, np.array([s.routed for s in scored]))
        summary["routed_cheaper"] = int(cheaper.sum())
        summary["routed_cheaper_wrong"] = int((cheaper & wrong).sum())
        cheapest = np.zeros(len(scored), dtype=int)
        summary["cheapest_differs"] = int(router.differs_from_top(all_labels, cheapest).sum())
    summary["tuned"] = [dict(t) for t in router.tuned]
    return summary
