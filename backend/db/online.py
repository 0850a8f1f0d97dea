"""Online runs: the persisted state of a run the worker drives, and the admin's run controls.

run_loops      one row per started run: the hierarchical-DAgger state (HierarchicalDAgger.
               state_dict(), plain JSON), the key of its dataset file, the round in flight (its
               RoundPlan), and whether every planned round is done.
online_rollouts which planned roll-out (run, plan index = RolloutSpec.rollout_id) each stored
               roll-out is; unique per (run, plan index), so a roll-out job run twice stores once.

Run controls (pause, resume, cancel, budget) change only the run row; the worker reads the row
before each job and defers or skips work accordingly. Every function here takes a write session
and locks the run row on PostgreSQL, so a control and a worker's update never interleave.
"""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.db.errors import Conflict, NotFound
from backend.db.models import (
    Evaluation,
    LabelTask,
    OnlineRollout,
    PolicyVersion,
    Run,
    RunLoop,
    RunStatus,
    TaskStatus,
)
from backend.supervisors.tiers import HUMAN_TIERS

# Runs in these states take no more work; the worker completes their jobs as no-ops.
TERMINAL_RUN_STATUSES: tuple[RunStatus, ...] = (
    RunStatus.done,
    RunStatus.failed,
    RunStatus.cancelled,
)
ACTIVE_RUN_STATUSES: tuple[RunStatus, ...] = (
    RunStatus.pending,
    RunStatus.running,
    RunStatus.waiting_for_labels,
)


def lock_run(session: Session, run_id: int) -> Run:
    """The run row, re-read and (on PostgreSQL) locked until the transaction ends."""
    query = select(Run).where(Run.id == run_id).execution_options(populate_existing=True)
    if session.get_bind().dialect.name == "postgresql":
        query = query.with_for_update()
    run = session.scalars(query).first()
    if run is None:
        raise NotFound(f"no run {run_id}")
    return run


def get_run_loop(session: Session, run_id: int) -> RunLoop | None:
    return session.get(RunLoop, run_id, populate_existing=True)


def round_rollouts(session: Session, run_id: int, global_round: int) -> list[OnlineRollout]:
    """The stored roll-outs of one round, in plan order."""
    return list(
        session.scalars(
            select(OnlineRollout)
            .where(OnlineRollout.run_id == run_id, OnlineRollout.global_round == global_round)
            .order_by(OnlineRollout.plan_index)
        )
    )


def _waiting_for_people(session: Session, run: Run, loop: RunLoop | None) -> bool:
    """True when the run's round in flight is a human tier's and its labels are not all in."""
    if loop is None or loop.plan is None:
        return False
    plan = loop.plan
    if plan["tier"] not in HUMAN_TIERS:
        return False
    stored = len(round_rollouts(session, run.id, int(plan["global_round"])))
    if stored < len(plan["rollouts"]):
        return False
    done = session.scalar(
        select(func.count())
        .select_from(LabelTask)
        .join(OnlineRollout, OnlineRollout.rollout_id == LabelTask.rollout_id)
        .where(
            OnlineRollout.run_id == run.id,
            OnlineRollout.global_round == int(plan["global_round"]),
            LabelTask.tier == plan["tier"],
            LabelTask.status == TaskStatus.done,
        )
    )
    return int(done or 0) < len(plan["rollouts"])


def _all_versions_scored(session: Session, run_id: int) -> bool:
    versions = session.scalar(
        select(func.count()).select_from(PolicyVersion).where(PolicyVersion.run_id == run_id)
    )
    scored = session.scalar(
        select(func.count()).select_from(Evaluation).where(Evaluation.run_id == run_id)
    )
    return int(scored or 0) >= int(versions or 0)


def pause_run(session: Session, run_id: int) -> Run:
    """Stop a run where it stands: no jobs run and no labelling work is handed out until resumed.

    Conflict if the run is finished (done, failed, cancelled); pausing a paused run is a no-op.
    """
    run = lock_run(session, run_id)
    if run.status in TERMINAL_RUN_STATUSES:
        raise Conflict(f"run {run_id} is {run.status}; only an unfinished run can be paused")
    run.status = RunStatus.paused
    session.flush()
    return run


def resume_run(session: Session, run_id: int) -> Run:
    """Let a paused run go on, in the status its progress implies. Conflict unless paused."""
    run = lock_run(session, run_id)
    if run.status != RunStatus.paused:
        raise Conflict(f"run {run_id} is {run.status}, not paused")
    loop = get_run_loop(session, run_id)
    if loop is None:
        run.status = RunStatus.pending
    elif loop.finished and _all_versions_scored(session, run_id):
        run.status = RunStatus.done
    elif _waiting_for_people(session, run, loop):
        run.status = RunStatus.waiting_for_labels
    else:
        run.status = RunStatus.running
    session.flush()
    return run


def cancel_run(session: Session, run_id: int) -> Run:
    """End a run for good: its queued jobs are skipped and its open labelling work withdrawn."""
    run = lock_run(session, run_id)
    if run.status in TERMINAL_RUN_STATUSES:
        raise Conflict(f"run {run_id} is already {run.status}")
    run.status = RunStatus.cancelled
    session.flush()
    return run


def set_budget(session: Session, run_id: int, budget: float | None) -> Run:
    """Set (or with None, lift) the run's total budget, in the ledger's cost units.

    Once the ledger total reaches it, the worker plans no more rounds, trims the last round to what
    the budget still affords, and finishes the run with the policy it has.
    """
    if budget is not None and not (budget >= 0 and budget < float("inf")):
        raise ValueError(f"budget must be a finite number >= 0, got {budget!r}")
    run = lock_run(session, run_id)
    if run.status in TERMINAL_RUN_STATUSES:
        raise Conflict(f"run {run_id} is {run.status}; its budget can no longer change")
    run.budget = budget
    session.flush()
    return run
