"""Hierarchical DAgger with greedy allocation (DESIGN.md §3; Laskey et al., CASE 2016).

    for each tier m of the hierarchy, cheapest first:
        repeat (a round):
            roll out the current policy (plan_round says from which configurations)
            tier m labels every visited state                 (the driver: now, or hours later)
            loss = mean loss of the policy against m on this round's states   (before retraining)
            update the dataset by the switching strategy, retrain, bump the policy version
            charge demos x m's cost per demo
        until loss <= ε, or K rounds have passed, or m's demonstrations are used up
        move up to tier m + 1:
            aggregate       keep all data from all tiers
            transfer        keep only the weights: the dataset restarts with m + 1's labels
            transfer_agree  keep the weights; the dataset restarts with m + 1's labels plus, on
                            m + 1's states, the policy's own controls where m + 1 agrees with the
                            policy within ε̃ (agreement.agrees, normalised units)

`HierarchicalDAgger` is this loop as a state machine, split where a driver may have to wait for
people: `plan_round()` says which states need labels next (tier, round, how many roll-outs of
which configurations and seeds, with which policy version and β), and `complete_round()` takes
the roll-outs and their labels once they have arrived. `state_dict()` is plain JSON, so a worker
can persist the loop between jobs (the policy and the dataset are saved separately). The offline
driver `run_offline` and the worker both run this one implementation.

Roll-out configurations and seeds are a pure function of the run's seed and the round, so a plan
asked for twice (say, by a worker retried after a crash) is the same plan, and complete_round
refuses a plan that is no longer the current one, so a retried job cannot apply a round twice.

Driving it from jobs (what run_offline does in one process):

    loop = HierarchicalDAgger(RunSpec.model_validate(settings))   # its untrained policy
    plan = loop.plan_round(spent)                 # None: the run is done (or its budget)
    for spec in plan.rollouts:                    # roll out policy version plan.policy_version
        r = rollout(PolicyController(loop.policy), spec.config, seed=spec.seed, beta=plan.beta,
                    supervisor=tier_supervisor_if_beta_or_programmatic, keep_worlds=True)
    labels = [label_rollout(loop.config.supervisor(plan.tier), r) for r in rs]  # programmatic
             # ... or, hours later, people's labels for every frame, in frame order
    record = loop.complete_round(plan, rs, labels)   # rs need frames, policy_controls, outcome
    save loop.state_dict() (JSON), loop.policy.save(path, version=loop.policy_version),
    loop.dataset.save(path); later HierarchicalDAgger.restore(state, policy, dataset)
"""

from __future__ import annotations

import math
import multiprocessing
import pickle
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from backend.learning.dataset import LabelledDataset
from backend.learning.frame_classifier import FrameClassifier
from backend.learning.policy import Policy, PolicyController
from backend.learning.rollouts import Controller, Rollout, check_labels, rollout
from backend.learning.routing import (
    NOT_LABELLED,
    Gate,
    PerStateSupervisor,
    RiskModel,
    Router,
    StepRecord,
    round_summary,
)
from backend.learning.spec import RunSpec, Strategy, seeded_policy
from backend.learning.training import TrainingConfig, mean_loss, train
from backend.sim.config import SceneConfig
from backend.sim.scenes import sample_scene
from backend.sim.seeds import derive_seed
from backend.supervisors.agreement import (
    ALL_COMPONENTS,
    HUMAN_COMPONENTS,
    agrees,
    control_distances,
)
from backend.supervisors.tiers import HUMAN_TIERS, SIMULATED_TIERS, cost_per_label

# Reasons for moving up a tier, in the order they are checked.
CONVERGED, DEMOS_EXHAUSTED, MAX_ROUNDS = "converged", "demos_exhausted", "max_rounds"

STATE_FORMAT = 2  # 2: the config is a RunSpec


# --- what a round needs, and what it did -------------------------------------------------------


@dataclass(frozen=True)
class RolloutSpec:
    """One roll-out to run: its run-wide id, its seed (for β-mixing) and its configuration."""

    rollout_id: int  # 0, 1, 2, ... over the whole run, in order
    seed: int
    config: SceneConfig

    def to_dict(self) -> dict[str, Any]:
        return {"rollout_id": self.rollout_id, "seed": self.seed, "config": self.config.to_dict()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RolloutSpec:
        return cls(
            int(data["rollout_id"]), int(data["seed"]), SceneConfig.from_dict(data["config"])
        )


@dataclass(frozen=True)
class RoundPlan:
    """Which states need labels next: roll out policy `policy_version` from these configurations,
    with β, and have `tier` label every frame. One labelled roll-out is one demonstration."""

    tier: str
    tier_index: int
    round: int  # 1, 2, ... within the tier
    global_round: int  # 1, 2, ... over the run
    policy_version: int
    beta: float
    rollouts: tuple[RolloutSpec, ...]

    @property
    def demos(self) -> int:
        return len(self.rollouts)

    def to_dict(self) -> dict[str, Any]:
        data = {f.name: getattr(self, f.name) for f in fields(self)}
        data["rollouts"] = [r.to_dict() for r in self.rollouts]
        return data

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RoundPlan:
        return cls(
            tier=str(data["tier"]),
            tier_index=int(data["tier_index"]),
            round=int(data["round"]),
            global_round=int(data["global_round"]),
            policy_version=int(data["policy_version"]),
            beta=float(data["beta"]),
            rollouts=tuple(RolloutSpec.from_dict(r) for r in data["rollouts"]),
        )


@dataclass(frozen=True)
class RoundRecord:
    """What one round did; one entry of the run's history."""

    tier: str
    round: int
    global_round: int
    demos: int  # demonstrations (labelled roll-outs) this round
    labels: int  # labels of this tier trained on this round (one per frame kept)
    # The policy's mean loss against the tier on this round's states, before training; None
    # when the round kept no label to measure it on.
    loss: float | None
    cost: float  # this round's charge: demos x the tier's cost per demo
    cumulative_cost: float
    policy_version: int  # the version trained this round
    dataset_size: int  # labels in the dataset it was trained on
    agreement_labels: int  # transfer_agree: policy controls added where the tier agreed
    train_loss: float | None  # the last training iteration's loss
    rollout_outcome: float  # mean outcome of this round's roll-outs (training configurations)
    advance: str | None  # why the run moved up a tier after this round, if it did
    # Frames whose labels were left out (a reviewer rejected them, or the person could not tell).
    left_out: int = 0
    # False: the round kept no label, so the policy was not retrained (and its version not bumped).
    trained: bool = True
    # Labels bought per tier (per-state runs: gated out frames buy none, audits buy several);
    # empty: every frame of every roll-out from the round's tier.
    bought: dict[str, int] = field(default_factory=dict)
    routing: dict[str, Any] | None = None  # per-state runs: what the gate and the router did

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RoundRecord:
        """From to_dict(); a record stored before a field existed takes that field's default."""
        return cls(**{f.name: data[f.name] for f in fields(cls) if f.name in data})


# --- the loop ----------------------------------------------------------------------------------


@dataclass
class _Progress:
    tier_index: int = 0
    round: int = 0  # rounds completed in the current tier
    global_round: int = 0  # rounds completed in the run
    demos_used: list[int] = field(default_factory=list)
    cumulative_cost: float = 0.0
    policy_version: int = 0
    next_rollout_id: int = 0
    stopped: str | None = None  # why the run finished early (finish())


class HierarchicalDAgger:
    """Hierarchical DAgger as a state machine: plan_round() -> (drive) -> complete_round()."""

    def __init__(
        self,
        config: RunSpec,
        policy: Policy | None = None,
        dataset: LabelledDataset | None = None,
    ) -> None:
        """`policy` None: the run's untrained policy (RunSpec.initial_policy, seeded by the run)."""
        self.config = config
        self.policy = policy if policy is not None else config.initial_policy()
        self.dataset = dataset if dataset is not None else LabelledDataset()
        self.history: list[RoundRecord] = []
        self._p = _Progress(demos_used=[0] * len(config.tiers))
        # Per-state runs (backend.learning.routing): the routing's chain and models, and the
        # risk model of the gate's second signal.
        self.router: Router | None = None
        training = {
            "epochs": config.epochs,
            "min_iterations": config.min_iterations,
            "max_iterations": config.max_iterations,
        }
        if config.routes:
            self.router = Router(
                config.chain,
                [corrected_by(upper) for upper in config.chain[1:]],
                eps=config.eps_agree,
                max_miss=config.max_miss,
                seed=config.seed,
                training=training,  # the difference models train by the policy's rule
                confidence=config.miss_confidence,
            )
        self.risk = RiskModel(config.seed, training) if config.risk_rate is not None else None

    # -- where the run stands -------------------------------------------------------------------

    @property
    def done(self) -> bool:
        return self._p.stopped is not None or self._p.tier_index >= len(self.config.tiers)

    @property
    def current_tier(self) -> str | None:
        return None if self.done else self.config.tiers[self._p.tier_index].tier

    @property
    def round(self) -> int:
        """Rounds completed in the current tier."""
        return self._p.round

    @property
    def policy_version(self) -> int:
        return self._p.policy_version

    @property
    def cumulative_cost(self) -> float:
        return self._p.cumulative_cost

    @property
    def demos_used(self) -> dict[str, int]:
        return {t.tier: n for t, n in zip(self.config.tiers, self._p.demos_used, strict=True)}

    def finish(self, reason: str = "stopped") -> None:
        """End the run where it stands (a budget reached, an admin's cancel): no more plans."""
        self._p.stopped = reason

    # -- which states need labels next ----------------------------------------------------------

    def affordable_demos(self, spent: float) -> int | None:
        """Demonstrations of the current tier that what is left of the budget pays for, having
        spent `spent` (None: no budget, or the tier is free)."""
        tier = self.config.tiers[min(self._p.tier_index, len(self.config.tiers) - 1)]
        if self.config.budget is None or tier.cost <= 0:
            return None
        return max(0, math.floor((self.config.budget - spent) / tier.cost + 1e-9))

    def plan_round(self, spent: float | None = None) -> RoundPlan | None:
        """The next round to roll out and label, or None when the run is done.

        Under a budget the round is cut to what the budget still affords, having spent `spent`
        (default: this loop's own account; a driver with a ledger passes the ledger's total). A
        cut round is the full round's first k roll-outs, as deterministic as a full one. When
        not one more demonstration is affordable the run finishes ("budget").
        """
        if self.done:
            return None
        affordable = self.affordable_demos(self.cumulative_cost if spent is None else spent)
        if affordable == 0:
            self.finish("budget")
            return None
        return self._plan(affordable)

    def _plan(self, most: int | None) -> RoundPlan:
        p, spec = self._p, self.config.tiers[self._p.tier_index]
        demos = min(self.config.rollouts_per_round, spec.demos - p.demos_used[p.tier_index])
        if most is not None:
            demos = min(demos, most)
        global_round = p.global_round + 1
        rollouts = tuple(
            RolloutSpec(
                rollout_id=p.next_rollout_id + i,
                seed=derive_seed(self.config.seed, global_round, i),
                config=sample_scene(
                    np.random.default_rng([self.config.seed, global_round, i]),
                    clutter=self.config.clutter,
                    p_in_corridor=self.config.p_in_corridor,
                    shapes=self.config.shapes.value,
                    name=f"round-{global_round}-{i}",
                ),
            )
            for i in range(demos)
        )
        first = p.global_round == 0
        return RoundPlan(
            tier=spec.tier.value,
            tier_index=p.tier_index,
            round=p.round + 1,
            global_round=global_round,
            policy_version=p.policy_version,
            beta=self.config.initial_beta if first else self.config.beta,
            rollouts=rollouts,
        )

    # -- these labels arrived --------------------------------------------------------------------

    def complete_round(
        self,
        plan: RoundPlan,
        rollouts: Sequence[Rollout],
        labels_per_rollout: Sequence[np.ndarray],
        kept: Sequence[np.ndarray] | None = None,
        *,
        label_tiers: Sequence[np.ndarray] | None = None,
        bought: Sequence[Mapping[str, np.ndarray]] | None = None,
        routing: dict[str, Any] | None = None,
    ) -> RoundRecord:
        """Take a planned round's roll-outs (frames and the policy's own controls are used) and
        the tier's labels for every frame of each, in the plan's order; update the dataset,
        retrain the policy in place, and account for the round.

        `kept`: per roll-out, which frames' labels count (a boolean per frame; default all). A
        frame left out (its label rejected by a reviewer, or the person could not tell) is in
        neither the ε test nor the dataset; its label's value is ignored. A round that keeps no
        frame at all is still a round (its demonstrations were paid for), but there is nothing
        to measure or learn: the policy is not retrained and its version stays (trained False).

        Per-state runs also pass, per roll-out, `label_tiers` (each frame's label is that tier's)
        and `bought` (tier -> which frames' labels were bought of it): the round is charged
        what was bought, at each tier's price per label. `routing` is recorded as given.
        """
        self._check_current(plan)
        if len(rollouts) != plan.demos or len(labels_per_rollout) != plan.demos:
            raise ValueError(
                f"round {plan.global_round} planned {plan.demos} roll-outs, got "
                f"{len(rollouts)} roll-outs and {len(labels_per_rollout)} label sets"
            )
        p, spec, cfg = self._p, self.config.tiers[plan.tier_index], self.config
        tier = spec.tier.value
        frames, states, labels, own, rollout_ids, ts = _stack_round(
            plan, rollouts, labels_per_rollout
        )
        keep = _kept_frames(plan, rollouts, kept)
        frame_tiers: str | np.ndarray = tier
        if label_tiers is not None:
            frame_tiers = np.concatenate([np.asarray(t, dtype=object) for t in label_tiers])
            if frame_tiers.shape != keep.shape:
                raise ValueError(f"label_tiers must name {keep.size} frames' tiers")
        # People (and the simulated people) correct rotation, extension and the turntable; their
        # gripper is the policy's own, so only those three are compared for them.
        compared = HUMAN_COMPONENTS if tier in HUMAN_TIERS else ALL_COMPONENTS
        if cfg.label_until_diverged is not None and plan.beta < 1:
            keep &= until_diverged(
                control_distances(labels, own, compared) > cfg.divergence,
                rollout_ids,
                cfg.label_until_diverged,
            )
        left_out = int((~keep).sum())
        if left_out:
            frames, states, labels = frames[keep], states[keep], labels[keep]
            own, rollout_ids, ts = own[keep], rollout_ids[keep], ts[keep]
            if not isinstance(frame_tiers, str):
                frame_tiers = frame_tiers[keep]
        trained = bool(keep.any())

        # The ε test: the current policy against this tier on the states it visited this round.
        loss = float(mean_loss(self.policy, frames, labels, states)) if trained else None

        # Update the dataset. Moving up already restarted it under transfer and transfer_agree.
        if trained:
            self.dataset.add(
                frames, labels, states=states, tier=frame_tiers, rollout_id=rollout_ids, t=ts
            )
        agreed = 0
        if trained and cfg.strategy == Strategy.transfer_agree and plan.tier_index > 0:
            # Where the new tier agrees with the policy (which carries the tiers below), the
            # policy's own control is added as a label too. The dataset knows only real tiers,
            # so these rows carry the new tier's name; they follow the round's own labels.
            same = agrees(labels, own, cfg.eps_agree, compared)
            agreed = int(same.sum())
            if agreed:
                self.dataset.add(
                    frames[same],
                    own[same],
                    states=states[same],
                    tier=tier,
                    rollout_id=rollout_ids[same],
                    t=ts[same],
                )

        # Retrain, from the current weights or (warm_start=False) from a fresh initialisation.
        train_losses: list[float] = []
        if trained:
            if not cfg.warm_start:
                fresh = seeded_policy(
                    self.policy.architecture, derive_seed(cfg.seed, plan.global_round, 1)
                )
                self.policy.load_state_dict(fresh.state_dict())
            train_losses = train(
                self.policy, self.dataset, self._training_config(plan.global_round)
            )
            p.policy_version += 1

        # Charge the demonstrations, or (per state) the labels bought.
        cost = plan.demos * spec.cost
        counts: dict[str, int] = {}
        if bought is not None:
            for per_rollout in bought:
                for name, mask in per_rollout.items():
                    counts[name] = counts.get(name, 0) + int(np.count_nonzero(mask))
            cost = sum(n * cost_per_label(name, cfg.tier_cost(name)) for name, n in counts.items())
        p.cumulative_cost += cost
        p.demos_used[plan.tier_index] += plan.demos
        p.round += 1
        p.global_round += 1
        p.next_rollout_id += plan.demos

        # Move up a tier? (A round with no label to measure cannot show convergence.)
        if loss is not None and loss <= cfg.epsilon:
            advance = CONVERGED
        elif p.demos_used[plan.tier_index] >= spec.demos:
            advance = DEMOS_EXHAUSTED
        elif p.round >= cfg.max_rounds_per_tier:
            advance = MAX_ROUNDS
        else:
            advance = None

        record = RoundRecord(
            tier=tier,
            round=plan.round,
            global_round=plan.global_round,
            demos=plan.demos,
            labels=int(labels.shape[0]),
            loss=loss,
            cost=cost,
            cumulative_cost=p.cumulative_cost,
            policy_version=p.policy_version,
            dataset_size=len(self.dataset),
            agreement_labels=agreed,
            train_loss=float(train_losses[-1]) if len(train_losses) else None,
            rollout_outcome=float(np.mean([r.outcome for r in rollouts])),
            advance=advance,
            left_out=left_out,
            trained=trained,
            bought=counts,
            routing=routing,
        )
        self.history.append(record)
        if advance is not None:
            self._move_up()
        return record

    def _move_up(self) -> None:
        self._p.tier_index += 1
        self._p.round = 0
        if self.config.strategy != Strategy.aggregate and not self.done:
            # Keep only the weights: the next tier's labels start a new dataset.
            self.dataset = self.dataset.subset(np.zeros(len(self.dataset), dtype=bool))

    def _check_current(self, plan: RoundPlan) -> None:
        """A plan completes once, and only while it is the current one (a retried job's stale
        plan must not be applied twice); a plan cut to a budget is checked as cut."""
        if self.done:
            raise ValueError(f"the run is done; round {plan.global_round} cannot be completed")
        expected = self._plan(plan.demos)
        if plan != expected:
            raise ValueError(
                f"plan for {plan.tier} round {plan.round} (run round {plan.global_round}, policy "
                f"v{plan.policy_version}) is not the current one: {expected.tier} round "
                f"{expected.round} (run round {expected.global_round}, policy "
                f"v{expected.policy_version})"
            )

    def _training_config(self, global_round: int) -> TrainingConfig:
        # A fresh, reproducible shuffle per round.
        return self.config.training(seed=derive_seed(self.config.seed, global_round))

    def gate_signals(self, plan: RoundPlan) -> tuple[bool, FrameClassifier | None]:
        """A per-state round's gate: whether it measures novelty, and its risk model (None: no
        risk signal). The first round demonstrates, so every state of it is labelled."""
        on_policy = plan.global_round > 1
        risk_model = self.risk.model if on_policy and self.risk is not None else None
        return on_policy and self.config.gate_rate is not None, risk_model

    # -- persistence ----------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything but the policy and the dataset, as plain JSON."""
        p = self._p
        return {
            "format": STATE_FORMAT,
            "config": self.config.model_dump(mode="json"),
            "tier_index": p.tier_index,
            "round": p.round,
            "global_round": p.global_round,
            "demos_used": list(p.demos_used),
            "cumulative_cost": p.cumulative_cost,
            "policy_version": p.policy_version,
            "next_rollout_id": p.next_rollout_id,
            "stopped": p.stopped,
            "history": [r.to_dict() for r in self.history],
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Resume from state_dict(); the policy and dataset must be the ones saved with it."""
        if state.get("format") != STATE_FORMAT:
            raise ValueError(
                f"DAgger state format {state.get('format')!r}, expected {STATE_FORMAT}"
            )
        if not RunSpec.model_validate(state["config"]).same_run(self.config):
            raise ValueError("the saved DAgger state belongs to a run with different settings")
        demos_used = [int(n) for n in state["demos_used"]]
        if len(demos_used) != len(self.config.tiers):
            raise ValueError("the saved DAgger state has demos for a different number of tiers")
        self._p = _Progress(
            tier_index=int(state["tier_index"]),
            round=int(state["round"]),
            global_round=int(state["global_round"]),
            demos_used=demos_used,
            cumulative_cost=float(state["cumulative_cost"]),
            policy_version=int(state["policy_version"]),
            next_rollout_id=int(state["next_rollout_id"]),
            stopped=state.get("stopped"),
        )
        self.history = [RoundRecord.from_dict(r) for r in state["history"]]

    @classmethod
    def restore(
        cls, state: Mapping[str, Any], policy: Policy, dataset: LabelledDataset
    ) -> HierarchicalDAgger:
        """A loop rebuilt from state_dict() with its saved policy and dataset."""
        loop = cls(RunSpec.model_validate(state["config"]), policy, dataset)
        loop.load_state_dict(state)
        return loop


def corrected_by(tier: str) -> tuple[int, ...]:
    """What a tier's label is compared on: the components the tier corrects (people and the
    simulated people leave the gripper as the policy's own)."""
    return HUMAN_COMPONENTS if tier in HUMAN_TIERS or tier in SIMULATED_TIERS else ALL_COMPONENTS


def _kept_frames(
    plan: RoundPlan, rollouts: Sequence[Rollout], kept: Sequence[np.ndarray] | None
) -> np.ndarray:
    """complete_round's `kept` masks checked and stacked (all True when None)."""
    if kept is None:
        return np.ones(sum(len(r) for r in rollouts), dtype=bool)
    if len(kept) != len(rollouts):
        raise ValueError(f"{len(kept)} kept masks for {len(rollouts)} roll-outs")
    masks = []
    for spec, done, mask in zip(plan.rollouts, rollouts, kept, strict=True):
        mask = np.asarray(mask)
        if mask.dtype != bool or mask.shape != (len(done),):
            raise ValueError(
                f"kept frames of roll-out {spec.rollout_id} must be {len(done)} booleans"
            )
        masks.append(mask)
    return np.concatenate(masks)


def until_diverged(disagree: np.ndarray, rollout_ids: np.ndarray, run: int) -> np.ndarray:
    """Per frame: does it come before (or end) the first `run` disagreements in a row of its
    roll-out? Frames in roll-out order; a roll-out that never disagrees so long keeps all."""
    keep = np.ones(disagree.shape[0], dtype=bool)
    for rid in np.unique(rollout_ids):
        (at,) = np.nonzero(rollout_ids == rid)
        streak = 0
        for i in at:
            if streak >= run:
                keep[i] = False
            else:
                streak = streak + 1 if disagree[i] else 0
    return keep


def _stack_round(
    plan: RoundPlan, rollouts: Sequence[Rollout], labels_per_rollout: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One round's frames, robot states, labels, policy controls, roll-out ids and steps."""
    frames, states, labels, own, ids, ts = [], [], [], [], [], []
    for spec, done, given in zip(plan.rollouts, rollouts, labels_per_rollout, strict=True):
        n = len(done)
        if n < 1:
            raise ValueError(f"roll-out {spec.rollout_id} has no frames")
        if done.policy_controls.shape != (n, 4):
            raise ValueError(f"roll-out {spec.rollout_id} needs one policy control per frame")
        frames.append(done.frames)
        states.append(np.asarray(done.states, dtype=np.float64).reshape(n, 4))
        labels.append(check_labels(given, n, f"labels of roll-out {spec.rollout_id}"))
        own.append(np.asarray(done.policy_controls, dtype=np.float64))
        ids.append(np.full(n, spec.rollout_id, dtype=np.int64))
        ts.append(np.arange(n, dtype=np.int64))
    return (
        np.concatenate(frames),
        np.concatenate(states),
        np.concatenate(labels),
        np.concatenate(own),
        np.concatenate(ids),
        np.concatenate(ts),
    )


# --- the offline driver ---------------------------------------------------------------------------


def run_offline(
    config: RunSpec,
    supervisors_by_tier: Mapping[str, Controller] | None = None,
    *,
    policy: Policy | None = None,
    dataset: LabelledDataset | None = None,
    progress: bool = True,
    processes: int = 1,
    on_round: Callable[[HierarchicalDAgger, RoundRecord], None] | None = None,
    state: Mapping[str, Any] | None = None,
    routing_sample: Path | None = None,
) -> tuple[Policy, list[RoundRecord]]:
    """Run hierarchical DAgger in-process with programmatic supervisors, start to finish.

    Each round's tier rides along in the roll-outs and labels every visited state there and then;
    everything else is plan_round/complete_round, as the worker runs it. `on_round(loop, record)`
    is called after every round (to save the history as it grows, say). Without
    `supervisors_by_tier`, each tier is the run's own (RunSpec.supervisor); `policy` None is the
    run's untrained policy. `state` (HierarchicalDAgger.state_dict(), saved with `policy` and
    `dataset`) resumes a stopped run where it stood: its finished rounds are not run again, and
    the rounds after are those an unstopped run would have run. processes > 1 runs a round's
    roll-outs in that many spawned processes (the same roll-outs: each resets the policy's
    controller and the supervisor from its seed). A per-state run (RunSpec.per_state) labels
    state by state in this process; resuming one also needs the folder its Router saved
    (`routing_sample`).
    """
    needed = [t.tier.value for t in config.tiers] + [t.value for t in config.routes]
    if supervisors_by_tier is None:
        supervisors_by_tier = {t: config.supervisor(t) for t in needed}
    missing = [t for t in needed if t not in supervisors_by_tier]
    if missing:
        raise ValueError(f"no supervisor given for tier {missing[0]!r}")
    loop = HierarchicalDAgger(config, policy, dataset)
    if state is not None:
        loop.load_state_dict(state)
        if routing_sample is not None:
            for part in (loop.router, loop.risk):
                if part is not None:
                    part.load(routing_sample, loop._p.global_round)
    while (plan := loop.plan_round()) is not None:
        if config.per_state:
            record = _per_state_round(loop, plan, supervisors_by_tier)
            if progress:
                print(_progress_line(record), file=sys.stderr, flush=True)
            if on_round is not None:
                on_round(loop, record)
            continue
        supervisor = supervisors_by_tier[plan.tier]
        bar = tqdm(
            total=plan.demos,
            desc=f"{plan.tier} round {plan.round}",
            unit="roll-out",
            file=sys.stderr,
            disable=not progress,
            leave=False,
        )
        jobs = [(spec, plan.beta) for spec in plan.rollouts]
        rollouts: list[Rollout] = []
        if processes > 1 and len(jobs) > 1:
            payload = pickle.dumps((loop.policy, supervisor))
            context = multiprocessing.get_context("spawn")
            n = min(processes, len(jobs))
            with context.Pool(n, initializer=_init_rollouts, initargs=(payload,)) as pool:
                for done in pool.imap(_pooled_rollout, jobs):
                    rollouts.append(done)
                    bar.update(1)
        else:
            controller = PolicyController(loop.policy)
            for job in jobs:
                rollouts.append(_rollout_with(controller, supervisor, job))
                bar.update(1)
        bar.close()
        labels = [r.supervisor_controls for r in rollouts]
        record = loop.complete_round(plan, rollouts, labels)
        if progress:
            print(_progress_line(record), file=sys.stderr, flush=True)
        if on_round is not None:
            on_round(loop, record)
    return loop.policy, loop.history


def _per_state_round(
    loop: HierarchicalDAgger, plan: RoundPlan, supervisors_by_tier: Mapping[str, Controller]
) -> RoundRecord:
    """One round of a per-state run (backend.learning.routing): roll out with a
    PerStateSupervisor riding along, gate each roll-out once it is over, buy what passed and
    where it was routed, learn from the audits, retrain; then refit the routing and the risk
    model for the next round."""
    cfg, router = loop.config, loop.router
    chain = router.chain if router is not None else (plan.tier,)
    tiers = [supervisors_by_tier[t] for t in chain]
    novelty, risk_model = loop.gate_signals(plan)
    controller = PolicyController(loop.policy)
    rollouts, labels, kept, label_tiers, bought = [], [], [], [], []
    steps_all: list[StepRecord] = []
    gates: list[Gate | None] = []
    for spec in plan.rollouts:
        overlap = router is not None and spec.rollout_id < cfg.overlap_rollouts
        if router is not None and not overlap and not router.ready:
            router.fit(plan.global_round)  # the overlap roll-outs are in
        rider = PerStateSupervisor(
            tiers,
            loop.policy,
            router,
            novelty=novelty,
            risk_model=risk_model,
            audit_rate=cfg.audit_rate,
            overlap=overlap,
        )
        done = rollout(controller, spec.config, seed=spec.seed, beta=plan.beta, supervisor=rider)
        steps = rider.episode()
        gate = None
        if novelty or risk_model is not None:
            gate = Gate.from_rates([*steps_all, *steps], cfg.gate_rate, cfg.risk_rate)
            steps = gate.applied(steps)
        gates.append(gate)
        chosen = np.array([s.chosen for s in steps])
        audited = np.array([s.audited for s in steps])
        rollouts.append(done)
        labels.append(done.supervisor_controls)
        kept.append(chosen != NOT_LABELLED)
        label_tiers.append(np.asarray(chain, dtype=object)[np.maximum(chosen, 0)])
        bought.append({t: (chosen == c) | audited for c, t in enumerate(chain)})
        if router is not None and audited.any():
            at = np.flatnonzero(audited)
            router.add(
                done.frames[at],
                done.states[at],
                np.stack([steps[i].labels for i in at]),
                np.full(at.size, spec.rollout_id),
                at,
            )
        steps_all.extend(steps)
        if router is not None and router.ready:  # the round's audits: its states as they are
            scored = [s for s in steps_all if s.audited and s.p_differ is not None]
            if scored:
                router.retune(
                    np.stack([s.p_differ for s in scored]),
                    router.differ(np.stack([s.labels for s in scored])),
                )
    record = loop.complete_round(
        plan,
        rollouts,
        labels,
        kept,
        label_tiers=label_tiers,
        bought=bought,
        routing=round_summary(router, chain, steps_all, gates),
    )
    if loop.done:
        return record
    if router is not None:
        router.fit(plan.global_round)
    if loop.risk is not None:
        for spec, done in zip(plan.rollouts, rollouts, strict=True):
            loop.risk.add(spec.rollout_id, done.frames, done.states, done.outcome)
        loop.risk.fit(plan.global_round)
    return record


def _rollout_with(
    controller: Controller, supervisor: Controller, job: tuple[RolloutSpec, float]
) -> Rollout:
    spec, beta = job
    return rollout(controller, spec.config, seed=spec.seed, beta=beta, supervisor=supervisor)


_ROLLOUT_PROCESS: dict[str, Any] = {}


def _init_rollouts(payload: bytes) -> None:
    import torch

    torch.set_num_threads(1)  # one process per core
    policy, supervisor = pickle.loads(payload)
    _ROLLOUT_PROCESS["controller"] = PolicyController(policy)
    _ROLLOUT_PROCESS["supervisor"] = supervisor


def _pooled_rollout(job: tuple[RolloutSpec, float]) -> Rollout:
    return _rollout_with(_ROLLOUT_PROCESS["controller"], _ROLLOUT_PROCESS["supervisor"], job)


def _progress_line(r: RoundRecord) -> str:
    moved = f", moving up ({r.advance})" if r.advance else ""
    return (
        f"[{r.tier} round {r.round}] {r.demos} demos, {r.labels} labels, loss {r.loss:.4f}, "
        f"dataset {r.dataset_size}, cost {r.cumulative_cost:.3f}, policy v{r.policy_version}{moved}"
    )
