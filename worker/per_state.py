"""Per-state runs online (backend.learning.routing): the worker gates and routes each stored
roll-out, each tier labels the frames it was sent, and a round trains on each frame's label from
the tier that gave it.

    rollout  roll the policy out (β-mixing, where asked, executes the run's own tier), then
             decide_recorded(): the ensemble's spread, the risk model's P(outcome 0) and the
             difference models' routing for every frame at once; the gate's thresholds come
             from the round's stored roll-outs and this one; one frame_routes row per frame;
             a label job per programmatic tier and a labelling task per human tier with frames
             to label (none: the roll-out is done)
    label    the tier labels the whole roll-out from its snapshots (its look-ahead and noise
             evolve as in a demonstration) and only the frames sent to it are stored and
             charged; people's assignments hold only those frames (backend.db.frame_routes);
             the roll-out is labelled once every tier sent frames has answered
    train    each frame's label from its chosen tier, the audits added to the overlap sample,
             complete_round(); then the difference models and the risk model refitted for the
             next round and saved

What differs from the offline driver (dagger._per_state_round), each because a round's roll-outs
are separate jobs here: the models learn at a round's end only (offline they are first fitted
as soon as the overlap roll-outs are in, and retuned on the audits after each roll-out), and a
roll-out's gate counts the round's roll-outs stored before it, whichever those are.

The router and the risk model (their samples and fitted models) are saved after each round as
one file per run and round under the data folder, which the next round's jobs load. A train job
retried rewrites the same file (everything in it is seeded by the run and the round).
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.db import frame_routes
from backend.db.frame_routes import routes_of
from backend.db.models import Frame, FrameRoute, Label, OnlineRollout, UnsureFrame
from backend.db.reviews import not_rejected
from backend.learning.dagger import (
    HierarchicalDAgger,
    RolloutSpec,
    RoundPlan,
    RoundRecord,
    corrected_by,
)
from backend.learning.rollouts import Rollout as DoneRollout
from backend.learning.routing import (
    NOT_LABELLED,
    Gate,
    StepRecord,
    decide_recorded,
    round_summary,
)
from backend.learning.spec import RunSpec
from backend.settings import Settings
from backend.supervisors.agreement import ALL_COMPONENTS
from backend.supervisors.tiers import HUMAN_TIERS
from worker.runstate import planned_rollouts, stored_rollout


def chain_of(spec: RunSpec, tier: str) -> tuple[str, ...]:
    """The tiers a state of a round of this tier may go to, cheapest first (frame_routes)."""
    return frame_routes.chain_of([t.value for t in spec.routes], spec.tiers[0].tier.value, tier)


# --- the router and the risk model between rounds -------------------------------------------------


def _routing_file(settings: Settings, run_id: int, after_round: int) -> Path:
    return settings.data_dir / "routing" / f"run-{run_id}" / f"after-round-{after_round}.pkl"


def load_routing(
    settings: Settings, loop: HierarchicalDAgger, run_id: int, after_round: int
) -> None:
    """Give the loop the router and risk model saved after this round (round 0: the fresh ones
    the loop was made with)."""
    if after_round == 0:
        return
    with _routing_file(settings, run_id, after_round).open("rb") as f:
        loop.router, loop.risk = pickle.load(f)  # written by this worker (save_routing)


def save_routing(
    settings: Settings, loop: HierarchicalDAgger, run_id: int, after_round: int
) -> None:
    path = _routing_file(settings, run_id, after_round)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(f".{os.getpid()}.part")
    with partial.open("wb") as f:
        pickle.dump((loop.router, loop.risk), f)
    partial.replace(path)


def forget_routing(settings: Settings, run_id: int, after_round: int) -> None:
    _routing_file(settings, run_id, after_round).unlink(missing_ok=True)


# --- a stored roll-out, routed ------------------------------------------------------------------


def decide(
    session: Session,
    loop: HierarchicalDAgger,
    plan: RoundPlan,
    spec: RolloutSpec,
    done: DoneRollout,
    run_id: int,
) -> list[dict[str, Any]]:
    """frame_routes rows (FrameRoute's columns, in t order) for a roll-out just done."""
    cfg, router = loop.config, loop.router
    novelty, risk_model = loop.gate_signals(plan)
    steps = decide_recorded(
        loop.policy,
        router,
        done.frames,
        done.states,
        seed=spec.seed,
        novelty=novelty,
        risk_model=risk_model,
        audit_rate=cfg.audit_rate,
        overlap=router is not None and spec.rollout_id < cfg.overlap_rollouts,
    )
    if novelty or risk_model is not None:
        spreads, risks = _round_signals(session, run_id, plan.global_round)
        own_spreads = [s.spread for s in steps if s.spread is not None]
        own_risks = [s.risk for s in steps if s.risk is not None]
        gate = Gate.from_values(
            np.concatenate([spreads, own_spreads]),
            np.concatenate([risks, own_risks]),
            cfg.gate_rate,
            cfg.risk_rate,
        )
        steps = gate.applied(steps)
    chain = chain_of(loop.config, plan.tier)

    def tier(index: int) -> str | None:
        return None if index == NOT_LABELLED else chain[index]

    return [
        {
            "chosen": tier(s.chosen),
            "routed": tier(s.routed),
            "audited": s.audited,
            "confidence": s.confidence,
            "spread": s.spread,
            "risk": s.risk,
            "p_differ": None if s.p_differ is None else [float(x) for x in s.p_differ],
            "said_differ": None if s.said_differ is None else [bool(x) for x in s.said_differ],
        }
        for s in steps
    ]


def shown_to_people(decisions: list[dict[str, Any]], chain: tuple[str, ...]) -> set[int]:
    """The steps every human tier of the chain is sent (its assignments' frames): where the
    quality frames are picked, so each person sent the roll-out meets them."""
    people = [t for t in chain if t in HUMAN_TIERS]
    if not people:
        return set()
    return {
        t
        for t, d in enumerate(decisions)
        if d["audited"] or (len(people) == 1 and d["chosen"] == people[0])
    }


def _round_signals(session: Session, run_id: int, global_round: int) -> tuple[np.ndarray, ...]:
    """The spreads and risks measured on the round's roll-outs stored so far."""
    rows = session.execute(
        select(FrameRoute.spread, FrameRoute.risk)
        .join(OnlineRollout, OnlineRollout.rollout_id == FrameRoute.rollout_id)
        .where(OnlineRollout.run_id == run_id, OnlineRollout.global_round == global_round)
    ).all()
    spreads = np.array([s for s, _ in rows if s is not None], dtype=np.float64)
    risks = np.array([r for _, r in rows if r is not None], dtype=np.float64)
    return spreads, risks


# --- a round, trained ----------------------------------------------------------------------------


def round_inputs(
    session: Session,
    store: Any,
    loop: HierarchicalDAgger,
    plan: RoundPlan,
    run_id: int,
    settings: Settings,
) -> dict[str, Any]:
    """complete_round's inputs for a per-state round, from what is stored: per roll-out its
    frames, each frame's label from its chosen tier (the policy's own where none: unused),
    which labels count (chosen, not rejected, not "can't tell"), each label's tier and what
    each tier sold; and the round's step records (every tier's label on audited frames) for
    round_summary. The loop gets the router and risk model of the round before, with this
    round's audits added to the router's sample."""
    load_routing(settings, loop, run_id, plan.global_round - 1)
    chain = chain_of(loop.config, plan.tier)
    top = chain[-1]
    left_alone = [c for c in ALL_COMPONENTS if c not in corrected_by(top)]
    out: dict[str, Any] = {k: [] for k in ("rollouts", "labels", "kept", "tiers", "bought")}
    out["steps"], audits = [], []
    for spec, (row, frames) in zip(
        plan.rollouts, planned_rollouts(session, run_id, plan), strict=True
    ):
        done = stored_rollout(store, row.config, row.seed, row.outcome, frames)
        routes = [route for _, route in routes_of(session, row.id)]
        if len(routes) != len(frames):
            raise RuntimeError(
                f"roll-out {row.id} has {len(routes)} routes for {len(frames)} frames"
            )
        given: dict[tuple[int, str], list[float]] = {
            (frame_id, str(tier)): control
            for frame_id, tier, control in session.execute(
                select(Label.frame_id, Label.tier, Label.control).where(Label.rollout_id == row.id)
            ).all()
        }
        counted = {
            (frame_id, str(tier))
            for frame_id, tier in session.execute(
                not_rejected(select(Label.frame_id, Label.tier).where(Label.rollout_id == row.id))
            ).all()
        }
        unsure = set(
            session.scalars(
                select(UnsureFrame.frame_id).where(UnsureFrame.frame_id.in_([f.id for f in frames]))
            )
        )
        labels = np.array(done.policy_controls, dtype=np.float64)
        kept = np.zeros(len(frames), dtype=bool)
        for t, (frame, route) in enumerate(zip(frames, routes, strict=True)):
            if route.chosen is not None:
                key = (frame.id, str(route.chosen))
                if key in given:
                    labels[t] = _standing_in(given, frame, route.chosen, top, left_alone)
                    kept[t] = key in counted and frame.id not in unsure
                elif frame.id not in unsure:
                    raise RuntimeError(f"roll-out {row.id} frame t={t} has no {route.chosen} label")
            every = None
            if route.audited and all((frame.id, tier) in given for tier in chain):
                every = np.stack([_standing_in(given, frame, c, top, left_alone) for c in chain])
                audits.append((done.frames[t], done.states[t], every, spec.rollout_id, t))
            out["steps"].append(
                StepRecord(
                    chosen=NOT_LABELLED if route.chosen is None else chain.index(route.chosen),
                    routed=NOT_LABELLED if route.routed is None else chain.index(route.routed),
                    audited=every is not None,
                    confidence=route.confidence,
                    labels=every,
                    spread=route.spread,
                    risk=route.risk,
                    p_differ=None if route.p_differ is None else np.array(route.p_differ),
                    said_differ=None if route.said_differ is None else np.array(route.said_differ),
                )
            )
        out["rollouts"].append(done)
        out["labels"].append(labels)
        out["kept"].append(kept)
        out["tiers"].append(np.array([r.chosen or top for r in routes], dtype=object))
        out["bought"].append({tier: np.array([r.sent_to(tier) for r in routes]) for tier in chain})
    if loop.router is not None and audits:
        frames_, states, every_, ids, ts = (np.stack(x) for x in zip(*audits, strict=True))
        loop.router.add(frames_, states, every_, ids, ts)
    return out


def _standing_in(
    given: dict[tuple[int, str], list[float]],
    frame: Frame,
    tier: str,
    top: str,
    left_alone: list[int],
) -> np.ndarray:
    """The tier's label of the frame as the round learns it: a cheaper tier's label stands in
    for the top tier's, so on what the top tier leaves as the policy's own it is the policy's
    own too."""
    label = np.asarray(given[(frame.id, tier)], dtype=np.float64).copy()
    if tier != top:
        label[left_alone] = np.asarray(frame.policy_control, dtype=np.float64)[left_alone]
    return label


def complete_round(
    loop: HierarchicalDAgger,
    plan: RoundPlan,
    inputs: dict[str, Any],
    run_id: int,
    settings: Settings,
) -> RoundRecord:
    """The round trained from round_inputs(); then the routing and the risk model refitted and
    saved for the next round."""
    router = loop.router
    record = loop.complete_round(
        plan,
        inputs["rollouts"],
        inputs["labels"],
        inputs["kept"],
        label_tiers=inputs["tiers"],
        bought=inputs["bought"],
        routing=round_summary(router, chain_of(loop.config, plan.tier), inputs["steps"], []),
    )
    if not loop.done:
        if router is not None:
            router.fit(plan.global_round)
        if loop.risk is not None:
            for spec, done in zip(plan.rollouts, inputs["rollouts"], strict=True):
                loop.risk.add(spec.rollout_id, done.frames, done.states, done.outcome)
            loop.risk.fit(plan.global_round)
        save_routing(settings, loop, run_id, plan.global_round)
    return record
