"""The job handlers that drive online runs, and the sweep that starts runs and closes rounds.

A run's life, one job at a time (each keyed, so it is enqueued once and applied once):

    start_run      check the settings, store the untrained policy as version 0, the loop's state
    plan_round g   HierarchicalDAgger.plan_round() (cut to the budget), saved as the round in
                   flight; one roll-out job per planned roll-out
    rollout g i    roll the policy out from the planned configuration, store frames, states,
                   the policy's controls and world snapshots; then a label job (programmatic
                   tier) or a labelling task for people (crowd, expert)
    label          a programmatic tier labels a stored roll-out from its world snapshots
    train g        once every roll-out of the round is labelled (by the worker or by people):
                   complete_round() -> dataset, retrained policy (a new version), the loop's
                   state; then plan_round g+1, unless the hierarchy is done
    evaluate v     the policy version on the test set: a score with the cumulative cost
    (the run is done when its loop is finished and every policy version is evaluated)

Handlers compute outside any transaction and apply everything in `ctx.commit()`, which is fenced
by the job's lease and marks the job done in the same transaction. Each also checks, from what
is stored, whether its effect is already there (a job run twice adds nothing twice), and the
database backs that with unique keys: roll-outs (run, plan index), labels and ledger rows (the
charge's idempotency key), policy versions (run, version), evaluations (run, version).
"""

from __future__ import annotations

import functools
import logging
import time
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.db import known_answers
from backend.db.frame_routes import add_frame_routes, tiers_to_ask
from backend.db.frames import FrameStore
from backend.db.jobs import JobKind, enqueue_job, failed_jobs, job_with_key
from backend.db.labelling import expire_leases, record_programmatic_labels
from backend.db.ledger import total_cost
from backend.db.models import (
    Evaluation,
    Job,
    Label,
    OnlineRollout,
    PolicyVersion,
    Rollout,
    RolloutStatus,
    Run,
    RunLoop,
    RunStatus,
    UnsureFrame,
)
from backend.db.online import (
    ACTIVE_RUN_STATUSES,
    TERMINAL_RUN_STATUSES,
    get_run_loop,
    lock_run,
    round_rollouts,
)
from backend.db.policies import add_policy_version, policy_store
from backend.db.reviews import not_rejected, rejected_label_keys
from backend.db.rollouts import create_rollout, frames_of, queue_for_labelling
from backend.db.runs import get_run, run_spec
from backend.db.schemas import FrameIn
from backend.learning.dagger import HierarchicalDAgger, RoundPlan
from backend.learning.dataset import LabelledDataset
from backend.learning.evaluation import evaluate
from backend.learning.policy import PolicyController
from backend.learning.rollouts import label_rollout, rollout
from backend.learning.spec import InvalidRunSpec
from backend.supervisors.tiers import HUMAN_TIERS
from worker import per_state
from worker.loop import Deferred, FinalFailure, Handler, JobContext, Worker, fail_run
from worker.runstate import (
    dataset_bytes,
    dataset_store,
    evaluation_configs,
    frame_store,
    load_dataset,
    load_policy,
    planned_rollouts,
    policy_bytes,
    stored_rollout,
)

log = logging.getLogger("ladder.worker")


# --- keys: one job per step of a run ------------------------------------------------------------


def start_key(run_id: int) -> str:
    return f"run:{run_id}:start"


def plan_key(run_id: int, global_round: int) -> str:
    return f"run:{run_id}:round:{global_round}:plan"


def rollout_key(run_id: int, plan_index: int) -> str:
    return f"run:{run_id}:rollout:{plan_index}"


def label_key(run_id: int, plan_index: int, tier: str) -> str:
    return f"run:{run_id}:rollout:{plan_index}:label:{tier}"


def train_key(run_id: int, global_round: int) -> str:
    return f"run:{run_id}:round:{global_round}:train"


def evaluate_key(run_id: int, version: int) -> str:
    return f"run:{run_id}:policy:{version}:evaluate"


def _enqueue(
    ctx_or_worker: JobContext | Worker,
    session: Session,
    kind: str,
    run_id: int,
    key: str,
    payload: dict[str, Any],
) -> Job:
    worker = ctx_or_worker.worker if isinstance(ctx_or_worker, JobContext) else ctx_or_worker
    return enqueue_job(
        session,
        kind,
        payload,
        run_id=run_id,
        idempotency_key=key,
        max_attempts=worker.worker_settings.max_attempts,
    )


# --- shared checks ------------------------------------------------------------------------------


def _active_run(ctx: JobContext, session: Session) -> Run | None:
    """The job's run, or None when it is finished (the job is then a no-op); paused defers."""
    run = get_run(session, ctx.run_id)
    if run.status in TERMINAL_RUN_STATUSES:
        ctx.result = {"skipped": f"run {run.id} is {run.status}"}
        return None
    if run.status == RunStatus.paused:
        raise Deferred(f"run {run.id} is paused")
    return run


def _current_plan(ctx: JobContext, loop_row: RunLoop | None, global_round: int) -> RoundPlan | None:
    if loop_row is None or loop_row.plan is None:
        ctx.result = {"skipped": f"no round in flight (wanted round {global_round})"}
        return None
    plan = RoundPlan.from_dict(loop_row.plan)
    if plan.global_round != global_round:
        ctx.result = {"skipped": f"round {plan.global_round} is in flight, not {global_round}"}
        return None
    return plan


def _set_status(run: Run, status: str) -> None:
    """Progress updates never override an admin's pause or a finished run."""
    if run.status not in TERMINAL_RUN_STATUSES and run.status != RunStatus.paused:
        run.status = status


def maybe_finish_run(session: Session, run: Run) -> bool:
    """Mark the run done once its loop is finished and every policy version has a score."""
    loop_row = get_run_loop(session, run.id)
    if loop_row is None or not loop_row.finished:
        return False
    versions = session.scalar(
        select(func.count()).select_from(PolicyVersion).where(PolicyVersion.run_id == run.id)
    )
    scored = session.scalar(
        select(func.count()).select_from(Evaluation).where(Evaluation.run_id == run.id)
    )
    if scored < versions:
        return False
    _set_status(run, RunStatus.done)
    session.flush()
    return run.status == RunStatus.done


def _labelled_in_round(session: Session, run_id: int, global_round: int) -> int:
    return int(
        session.scalar(
            select(func.count())
            .select_from(OnlineRollout)
            .join(Rollout, Rollout.id == OnlineRollout.rollout_id)
            .where(
                OnlineRollout.run_id == run_id,
                OnlineRollout.global_round == global_round,
                Rollout.status == RolloutStatus.labelled,
            )
        )
        or 0
    )


def maybe_enqueue_train(worker: JobContext | Worker, session: Session, run: Run) -> bool:
    """Queue the round's training once every planned roll-out is stored and labelled."""
    loop_row = get_run_loop(session, run.id)
    if loop_row is None or loop_row.plan is None:
        return False
    plan = loop_row.plan
    g, demos = int(plan["global_round"]), len(plan["rollouts"])
    labelled = _labelled_in_round(session, run.id, g)
    if labelled < demos:
        return False
    _enqueue(worker, session, JobKind.train, run.id, train_key(run.id, g), {"round": g})
    _set_status(run, RunStatus.running)
    return True


# --- handlers -----------------------------------------------------------------------------------


def handle_start_run(ctx: JobContext) -> None:
    with ctx.db.session(write=False) as session:
        run = _active_run(ctx, session)
        if run is None:
            return
        if get_run_loop(session, run.id) is not None:
            ctx.result = {"skipped": "already started"}
            return
        spec = run_spec(run)  # InvalidRunSpec: final (FinalFailure), the run fails naming it
        loop = HierarchicalDAgger(spec)
        policy, first_tier = loop.policy, loop.current_tier
        weights = policy_bytes(policy, 0, {"run_id": run.id, "untrained": True})
    store = policy_store(ctx.settings.policies_dir)
    with ctx.commit() as session:
        run = lock_run(session, ctx.run_id)
        if run.status in TERMINAL_RUN_STATUSES:
            return
        add_policy_version(
            session,
            run.id,
            first_tier,
            0,
            weights,
            store,
            version=0,
            metrics={"untrained": True},
        )
        session.add(RunLoop(run_id=run.id, dagger_state=loop.state_dict(), finished=False))
        session.flush()
        _set_status(run, RunStatus.running)
        run.current_tier, run.round = first_tier, 0
        _enqueue(
            ctx,
            session,
            JobKind.evaluate,
            run.id,
            evaluate_key(run.id, 0),
            {"version": 0, "cumulative_cost": 0.0},
        )
        _enqueue(ctx, session, JobKind.plan_round, run.id, plan_key(run.id, 1), {"round": 1})
        ctx.result = {"policy_version": 0, "first_tier": first_tier}


def handle_plan_round(ctx: JobContext) -> None:
    g = int(ctx.payload["round"])
    with ctx.db.session(write=False) as session:
        run = _active_run(ctx, session)
        if run is None:
            return
        loop_row = get_run_loop(session, run.id)
        if loop_row is None or loop_row.plan is not None or loop_row.finished:
            ctx.result = {"skipped": "round already planned or run finished"}
            return
        loop = HierarchicalDAgger(run_spec(run))
        loop.load_state_dict(loop_row.dagger_state)
        if loop.state_dict()["global_round"] != g - 1:  # a stale job otherwise
            ctx.result = {"skipped": f"the loop is past round {g}"}
            return
        # The ledger is what the run has spent (people's labels included); the loop trims the
        # round to what the budget still affords, or finishes the run.
        plan = loop.plan_round(spent=total_cost(session, run.id))
    with ctx.commit() as session:
        run = lock_run(session, ctx.run_id)
        loop_row = get_run_loop(session, run.id)
        if plan is None:
            loop_row.dagger_state = loop.state_dict()
            loop_row.finished = True
            session.flush()
            maybe_finish_run(session, run)
            ctx.result = {"finished": loop.state_dict().get("stopped") or "hierarchy done"}
            return
        loop_row.plan = plan.to_dict()
        _set_status(run, RunStatus.running)
        run.current_tier, run.round = plan.tier, plan.round
        for spec in plan.rollouts:
            _enqueue(
                ctx,
                session,
                JobKind.rollout,
                run.id,
                rollout_key(run.id, spec.rollout_id),
                {"round": g, "plan_index": spec.rollout_id},
            )
        session.flush()
        ctx.result = {"tier": plan.tier, "round": plan.round, "demos": plan.demos}


def handle_rollout(ctx: JobContext) -> None:
    g, index = int(ctx.payload["round"]), int(ctx.payload["plan_index"])
    with ctx.db.session(write=False) as session:
        run = _active_run(ctx, session)
        if run is None:
            return
        plan = _current_plan(ctx, get_run_loop(session, run.id), g)
        if plan is None:
            return
        if session.scalars(
            select(OnlineRollout).where(
                OnlineRollout.run_id == run.id, OnlineRollout.plan_index == index
            )
        ).first():
            ctx.result = {"skipped": f"roll-out {index} already stored"}
            return
        spec = next(s for s in plan.rollouts if s.rollout_id == index)
        policy = load_policy(session, ctx.settings, run.id, plan.policy_version)
        run_settings = run_spec(run)
        # β > 0 only with programmatic tiers (RunSpec refuses it with people).
        supervisor = run_settings.supervisor(plan.tier, spec.seed) if plan.beta > 0 else None
        routing = None
        if run_settings.per_state:
            routing = HierarchicalDAgger(run_settings, policy)
            per_state.load_routing(ctx.settings, routing, run.id, g - 1)
    done = rollout(
        PolicyController(policy),
        spec.config,
        seed=spec.seed,
        beta=plan.beta,
        supervisor=supervisor,
        keep_worlds=True,
    )
    frames = [
        FrameIn(
            image=done.frames[t],
            state=done.states[t],
            policy_control=done.policy_controls[t],
            world_snapshot=done.snapshots[t],
        )
        for t in range(len(done))
    ]
    decisions, for_people = None, range(len(done)) if plan.tier in HUMAN_TIERS else ()
    if routing is not None:
        with ctx.db.session(write=False) as session:
            decisions = per_state.decide(session, routing, plan, spec, done, ctx.run_id)
        for_people = per_state.shown_to_people(
            decisions, per_state.chain_of(run_settings, plan.tier)
        )
    # A few frames of a roll-out people will label get the simulated expert's answers (the
    # planner, outside the transaction): unannounced, they measure each person's quality.
    quality = []
    if for_people:
        snapshots = [s if t in for_people else None for t, s in enumerate(done.snapshots)]
        quality = known_answers.answer_rollout_frames(snapshots, spec.seed)
    store = frame_store(ctx.settings)
    with ctx.commit() as session:
        run = lock_run(session, ctx.run_id)
        stored = create_rollout(
            session,
            run.id,
            g,
            plan.policy_version,
            frames,
            store,
            tier=plan.tier,
            seed=spec.seed,
            config=spec.config.to_dict(),
            outcome=done.outcome,
        )
        session.add(
            OnlineRollout(run_id=run.id, global_round=g, plan_index=index, rollout_id=stored.id)
        )
        session.flush()
        asked = [plan.tier]
        if routing is not None:
            add_frame_routes(session, run.id, stored.id, decisions)
            asked = tiers_to_ask(session, stored.id, per_state.chain_of(run_settings, plan.tier))
        for tier in asked:
            if tier in HUMAN_TIERS:  # routed: an assignment of only the frames sent to the tier
                queue_for_labelling(session, stored.id, tier)
            else:
                _enqueue(
                    ctx,
                    session,
                    JobKind.label,
                    run.id,
                    label_key(run.id, index, tier),
                    {"round": g, "plan_index": index, "rollout_id": stored.id, "tier": tier},
                )
        if not asked:  # the gate left every frame unlabelled: nothing to wait for
            stored.status = RolloutStatus.labelled
            session.flush()
            maybe_enqueue_train(ctx, session, run)
        if for_people:
            known_answers.add_rollout_known_answers(session, stored.id, quality, spec.seed)
            if len(round_rollouts(session, run.id, g)) >= plan.demos:
                _set_status(run, RunStatus.waiting_for_labels)
        ctx.result = {"rollout_id": stored.id, "outcome": done.outcome, "frames": len(frames)}


def handle_label(ctx: JobContext) -> None:
    rollout_id, tier = int(ctx.payload["rollout_id"]), str(ctx.payload["tier"])
    key = label_key(ctx.run_id, int(ctx.payload["plan_index"]), tier)
    with ctx.db.session(write=False) as session:
        run = _active_run(ctx, session)
        if run is None:
            return
        row = session.get(Rollout, rollout_id)
        if row is None or row.run_id != run.id:
            raise RuntimeError(f"roll-out {rollout_id} is not run {run.id}'s")
        if row.status == RolloutStatus.labelled:
            ctx.result = {"skipped": f"roll-out {rollout_id} is already labelled"}
            return
        frames = frames_of(session, rollout_id)
        stored = stored_rollout(
            frame_store(ctx.settings), row.config, row.seed, row.outcome, frames
        )
        supervisor = run_spec(run).supervisor(tier)
    labels = label_rollout(supervisor, stored)  # reseeds it with the roll-out's own seed
    with ctx.commit() as session:
        run = lock_run(session, ctx.run_id)
        # Of a roll-out routed per state, only the frames sent to the tier are stored.
        entry = record_programmatic_labels(
            session, run.id, rollout_id, tier, labels.tolist(), idempotency_key=key
        )
        maybe_enqueue_train(ctx, session, run)
        ctx.result = {"rollout_id": rollout_id, "labels": entry.labels, "cost": entry.amount}


def _round_inputs(
    session: Session, store: FrameStore, run_id: int, plan: RoundPlan
) -> tuple[list[Any], list[Any], list[Any]]:
    """The round's stored roll-outs, their labels by the round's tier and which frames' labels
    count, in plan order. A frame's label is left out when an admin rejected it; a frame the
    person could not tell has no label and is left out too (its label is the policy's own,
    unused). Any other frame without a label is an error."""
    import numpy as np

    rollouts, labels, kept = [], [], []
    for row, frames in planned_rollouts(session, run_id, plan):
        given = session.execute(
            select(Label.frame_id, Label.control).where(
                Label.rollout_id == row.id, Label.tier == plan.tier
            )
        ).all()
        control_of = {frame_id: control for frame_id, control in given}
        unsure = set(
            session.scalars(
                select(UnsureFrame.frame_id).where(UnsureFrame.frame_id.in_([f.id for f in frames]))
            )
        )
        missing = [f.t for f in frames if f.id not in control_of and f.id not in unsure]
        if missing or len(control_of) + len(unsure) < len(frames):
            raise RuntimeError(
                f"roll-out {row.id} has {len(control_of)} {plan.tier} labels and "
                f"{len(unsure)} frames 'I can't tell' for {len(frames)} frames"
            )
        # A label an admin rejected is left out of training (its frame with it).
        counted = set(
            session.scalars(
                not_rejected(
                    select(Label.frame_id).where(
                        Label.rollout_id == row.id, Label.tier == plan.tier
                    )
                )
            )
        )
        rollouts.append(stored_rollout(store, row.config, row.seed, row.outcome, frames))
        labels.append(
            np.asarray(
                [control_of.get(f.id, f.policy_control) for f in frames], dtype=np.float64
            ).reshape(-1, 4)
        )
        kept.append(np.asarray([f.id in counted for f in frames], dtype=bool))
    return rollouts, labels, kept


def without_rejected(session: Session, run_id: int, dataset: LabelledDataset) -> LabelledDataset:
    """The aggregated dataset less the rows of labels rejected since they were added (a
    transfer_agree row at the same frame and tier goes too: it agreed with a rejected label)."""
    import numpy as np

    rejected = rejected_label_keys(session, run_id)
    if not rejected or not len(dataset):
        return dataset
    plan_index = dict(
        session.execute(
            select(OnlineRollout.rollout_id, OnlineRollout.plan_index).where(
                OnlineRollout.run_id == run_id
            )
        ).all()
    )
    keys = {(plan_index[r], t, tier) for r, t, tier in rejected if r in plan_index}
    drop = np.fromiter(
        (
            (int(r), int(t), str(tier)) in keys
            for r, t, tier in zip(dataset.rollout_ids, dataset.ts, dataset.tiers, strict=True)
        ),
        dtype=bool,
        count=len(dataset),
    )
    return dataset.subset(~drop) if drop.any() else dataset


def handle_train(ctx: JobContext) -> None:
    g = int(ctx.payload["round"])
    with ctx.db.session(write=False) as session:
        run = _active_run(ctx, session)
        if run is None:
            return
        loop_row = get_run_loop(session, run.id)
        plan = _current_plan(ctx, loop_row, g)
        if plan is None:
            return
        policy = load_policy(session, ctx.settings, run.id, plan.policy_version)
        dataset = without_rejected(
            session, run.id, load_dataset(ctx.settings, loop_row.dataset_key)
        )
        loop = HierarchicalDAgger(run_spec(run), policy, dataset)
        loop.load_state_dict(loop_row.dagger_state)
        old_dataset_key = loop_row.dataset_key
        if loop.config.per_state:
            inputs = per_state.round_inputs(
                session, frame_store(ctx.settings), loop, plan, run.id, ctx.settings
            )
        else:
            rollouts, labels, kept = _round_inputs(session, frame_store(ctx.settings), run.id, plan)
    if loop.config.per_state:
        record = per_state.complete_round(loop, plan, inputs, run.id, ctx.settings)
    else:
        record = loop.complete_round(plan, rollouts, labels, kept)
    data_key = dataset_store(ctx.settings).put(dataset_bytes(loop.dataset))
    store = policy_store(ctx.settings.policies_dir)
    with ctx.commit() as session:
        run = lock_run(session, ctx.run_id)
        if record.trained:
            weights = policy_bytes(loop.policy, record.policy_version, {"run_id": ctx.run_id})
            add_policy_version(
                session,
                run.id,
                record.tier,
                record.round,
                weights,
                store,
                version=record.policy_version,
                metrics=record.to_dict(),
            )
        loop_row = get_run_loop(session, run.id)
        loop_row.dagger_state = loop.state_dict()
        loop_row.dataset_key = data_key
        loop_row.plan = None
        loop_row.finished = loop.done
        run.round = record.round
        if loop.current_tier is not None:
            run.current_tier = loop.current_tier
            if record.advance:
                run.round = 0
        _set_status(run, RunStatus.running)
        if record.trained:
            cost = total_cost(session, run.id)
            _enqueue(
                ctx,
                session,
                JobKind.evaluate,
                run.id,
                evaluate_key(run.id, record.policy_version),
                {"version": record.policy_version, "cumulative_cost": cost},
            )
        if not loop.done:
            next_round = {"round": g + 1}
            _enqueue(ctx, session, JobKind.plan_round, run.id, plan_key(run.id, g + 1), next_round)
        session.flush()
        if not record.trained:
            # Nothing new to score; the last round's end is the run's end.
            maybe_finish_run(session, run)
        ctx.result = {
            "policy_version": record.policy_version,
            "loss": record.loss,
            "advance": record.advance,
            "dataset_size": record.dataset_size,
        }
        if not record.trained:
            ctx.result["skipped"] = (
                f"round {g}: no label to train on (all {record.left_out} were rejected or "
                "'I can't tell'); the policy stays at version "
                f"{record.policy_version}"
            )
    if old_dataset_key and old_dataset_key != data_key:
        # The previous round's dataset is referenced by nothing now (content-addressed).
        dataset_store(ctx.settings).path(old_dataset_key).unlink(missing_ok=True)
    if loop.config.per_state:  # the round before's routing: no job of this run reads it now
        per_state.forget_routing(ctx.settings, ctx.run_id, g - 1)


def handle_evaluate(ctx: JobContext) -> None:
    version = int(ctx.payload["version"])
    with ctx.db.session(write=False) as session:
        run = get_run(session, ctx.run_id)
        if run.status in (RunStatus.failed, RunStatus.cancelled):
            ctx.result = {"skipped": f"run {run.id} is {run.status}"}
            return
        if run.status == RunStatus.paused:
            raise Deferred(f"run {run.id} is paused")
        if session.scalars(
            select(Evaluation).where(
                Evaluation.run_id == run.id, Evaluation.policy_version == version
            )
        ).first():
            ctx.result = {"skipped": f"policy version {version} is already evaluated"}
            return
        policy = load_policy(session, ctx.settings, run.id, version)
        configs = evaluation_configs(run_spec(run))
    result = evaluate(PolicyController(policy), configs, processes=1)
    from backend.db.policies import add_evaluation

    with ctx.commit() as session:
        run = lock_run(session, ctx.run_id)
        add_evaluation(
            session,
            run.id,
            version,
            result.outcomes,
            cumulative_cost=float(ctx.payload.get("cumulative_cost", 0.0)),
        )
        session.flush()
        maybe_finish_run(session, run)
        ctx.result = {"policy_version": version, "score": result.score}


def _final_on_bad_settings(handler: Handler) -> Handler:
    """A run whose stored settings do not validate is a decision, not a glitch: FinalFailure."""

    @functools.wraps(handler)
    def run(ctx: JobContext) -> None:
        try:
            handler(ctx)
        except InvalidRunSpec as exc:
            raise FinalFailure(str(exc)) from exc

    return run


HANDLERS: dict[str, Handler] = {
    JobKind.start_run: _final_on_bad_settings(handle_start_run),
    JobKind.plan_round: _final_on_bad_settings(handle_plan_round),
    JobKind.rollout: _final_on_bad_settings(handle_rollout),
    JobKind.label: _final_on_bad_settings(handle_label),
    JobKind.train: _final_on_bad_settings(handle_train),
    JobKind.evaluate: _final_on_bad_settings(handle_evaluate),
}


# --- the sweep ----------------------------------------------------------------------------------


class Sweep:
    """The worker's sweep (every `sweep_seconds`): `sweep_runs`, and labelling leases run out
    expired at most once a minute (it writes, and SQLite has one writer)."""

    def __init__(self, lease_expiry_seconds: float = 60.0):
        self.lease_expiry_seconds = lease_expiry_seconds
        self.last_lease_expiry = -float("inf")

    def __call__(self, worker: Worker) -> None:
        sweep_runs(worker)
        now = time.monotonic()
        if now - self.last_lease_expiry >= self.lease_expiry_seconds:
            self.last_lease_expiry = now
            with worker.db.session() as session:
                expire_leases(session)


def sweep_runs(worker: Worker) -> None:
    """Start new runs, close rounds whose labels came in from people, fail runs with dead jobs.

    Every worker sweeps; the job keys make it harmless that several do so at once. Reads first,
    writes only when there is something to do (SQLite has one writer at a time).
    """
    with worker.db.session(write=False) as session:
        pending = [
            run_id
            for run_id in session.scalars(select(Run.id).where(Run.status == RunStatus.pending))
            if job_with_key(session, start_key(run_id)) is None
        ]
        waiting = list(
            session.scalars(
                select(Run.id)
                .join(RunLoop, RunLoop.run_id == Run.id)
                .where(Run.status.in_((RunStatus.running, RunStatus.waiting_for_labels)))
                .where(RunLoop.plan.is_not(None))
            )
        )
        broken = failed_jobs(session, ACTIVE_RUN_STATUSES)
        # Rounds fully labelled (by people, typically) whose training is not queued yet.
        closable = []
        for run_id in waiting:
            loop_row = get_run_loop(session, run_id)
            if loop_row is None or loop_row.plan is None:
                continue
            g = int(loop_row.plan["global_round"])
            if job_with_key(session, train_key(run_id, g)) is not None:
                continue
            if _labelled_in_round(session, run_id, g) >= len(loop_row.plan["rollouts"]):
                closable.append(run_id)
    for run_id in pending:
        with worker.db.session() as session:
            _enqueue(worker, session, JobKind.start_run, run_id, start_key(run_id), {})
    for run_id in closable:
        with worker.db.session() as session:
            maybe_enqueue_train(worker, session, lock_run(session, run_id))
    for run_id, job_id, kind, status, error in broken:
        with worker.db.session() as session:
            fail_run(session, run_id, f"{kind} job {job_id} {status}: {error or ''}".strip())
    if pending or closable:
        log.info("sweep: started %s, closing rounds of %s", pending, closable)
