"""The job queue's SQL, all of it: enqueue idempotently, claim with a lease, renew or release the
lease, finish or retry, and find jobs (by key, failed ones, the admin's list, the metrics' counts).
The worker (worker/loop.py, worker/handlers.py), the admin's job list and the metrics call these;
nothing else writes jobs.

Claiming: PostgreSQL selects the next due job `FOR UPDATE SKIP LOCKED` (any number of workers on
any number of machines); SQLite claims inside a `BEGIN IMMEDIATE` transaction. A job whose lease
ran out (its worker died) is claimable again; after `max_attempts` claims it is `dead`.
Every state change checks the lease owner (LeaseLost otherwise), so a worker that lost its lease
cannot finish a job someone else now holds.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime, timedelta
from enum import StrEnum
from typing import Any

from sqlalchemy import Row, and_, func, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.db.base import utcnow
from backend.db.errors import Conflict
from backend.db.models import Job, JobStatus, Run, RunStatus


class JobKind(StrEnum):
    """The kinds of a run's jobs, one handler each (worker.handlers.HANDLERS); the queue itself
    takes any kind."""

    start_run = "start_run"
    plan_round = "plan_round"
    rollout = "rollout"
    label = "label"
    train = "train"
    evaluate = "evaluate"


class LeaseLost(Conflict):
    """The job is not (or no longer) leased to this owner; nothing of it may be applied."""


def enqueue_job(
    session: Session,
    kind: str,
    payload: dict[str, Any] | None = None,
    *,
    run_id: int | None = None,
    idempotency_key: str | None = None,
    run_after: datetime | None = None,
    max_attempts: int = 5,
) -> Job:
    """Queue a job; with an idempotency_key, enqueueing it again returns the existing job."""
    if max_attempts < 1:
        raise ValueError("max_attempts must be >= 1")
    if idempotency_key is not None:
        existing = job_with_key(session, idempotency_key)
        if existing is not None:
            return existing
    job = Job(
        kind=kind,
        payload=dict(payload or {}),
        run_id=run_id,
        idempotency_key=idempotency_key,
        run_after=run_after or utcnow(),
        max_attempts=max_attempts,
        status=JobStatus.queued,
    )
    try:
        with session.begin_nested():
            session.add(job)
    except IntegrityError:
        existing = None if idempotency_key is None else job_with_key(session, idempotency_key)
        if existing is None:
            raise
        return existing
    return job


def job_with_key(session: Session, idempotency_key: str) -> Job | None:
    """The job enqueued with this idempotency key, if any."""
    return session.scalars(select(Job).where(Job.idempotency_key == idempotency_key)).first()


def list_jobs(
    session: Session,
    *,
    run_id: int | None = None,
    status: str | None = None,
    limit: int = 200,
) -> list[Job]:
    """The worker's jobs, newest first: all, one run's, or those in one status (dead, ...)."""
    query = select(Job).order_by(Job.id.desc()).limit(limit)
    if run_id is not None:
        query = query.where(Job.run_id == run_id)
    if status is not None:
        query = query.where(Job.status == status)
    return list(session.scalars(query))


def live_job_counts(session: Session) -> dict[tuple[str, str], int]:
    """How many jobs there are of each (kind, status), done ones left out: the index on status
    keeps this a look at the live part of the table."""
    return {
        (kind, status): count
        for kind, status, count in session.execute(
            select(Job.kind, Job.status, func.count())
            .where(Job.status != JobStatus.done)
            .group_by(Job.kind, Job.status)
        )
    }


def failed_jobs(session: Session, run_statuses: Sequence[RunStatus]) -> list[Row]:
    """(run_id, id, kind, status, last_error) of the dead or failed jobs whose run is in one of
    `run_statuses`."""
    return list(
        session.execute(
            select(Job.run_id, Job.id, Job.kind, Job.status, Job.last_error)
            .join(Run, Run.id == Job.run_id)
            .where(
                Job.status.in_((JobStatus.dead, JobStatus.failed)),
                Run.status.in_(run_statuses),
            )
        )
    )


def claim_job(
    session: Session,
    owner: str,
    lease_seconds: float,
    *,
    kinds: Sequence[str] | None = None,
    now: datetime | None = None,
) -> Job | None:
    """Lease the oldest due job (queued, or running with an expired lease) to `owner`.

    Call in a write session; the claim holds once it commits. Jobs out of attempts become dead.
    """
    now = now or utcnow()
    due = or_(
        and_(Job.status == JobStatus.queued, Job.run_after <= now),
        and_(Job.status == JobStatus.running, Job.lease_expires_at <= now),
    )
    query = select(Job).where(due).order_by(Job.run_after, Job.id).limit(1)
    if kinds:
        query = query.where(Job.kind.in_(list(kinds)))
    if session.get_bind().dialect.name == "postgresql":
        query = query.with_for_update(skip_locked=True)
    while True:
        job = session.scalars(query).first()
        if job is None:
            return None
        if job.attempts >= job.max_attempts:
            job.status = JobStatus.dead
            job.last_error = (
                job.last_error or ""
            ) + f"\nlease expired after {job.attempts} attempts"
            job.lease_owner = None
            job.lease_expires_at = None
            job.finished_at = now
            session.flush()
            continue
        job.status = JobStatus.running
        job.attempts += 1
        job.lease_owner = owner
        job.lease_expires_at = now + timedelta(seconds=lease_seconds)
        session.flush()
        return job


def held_job(session: Session, job_id: int, owner: str) -> Job:
    """The job row, locked on PostgreSQL, if `owner` still holds its lease; else LeaseLost.

    Fencing: a job's effects are written after this in the same transaction.
    """
    query = select(Job).where(Job.id == job_id).execution_options(populate_existing=True)
    if session.get_bind().dialect.name == "postgresql":
        query = query.with_for_update()
    job = session.scalars(query).first()
    if job is None or job.status != JobStatus.running or job.lease_owner != owner:
        holder = "no such job" if job is None else f"{job.status}, lease {job.lease_owner}"
        raise LeaseLost(f"job {job_id} is no longer leased to {owner} ({holder})")
    return job


def renew_lease(session: Session, job_id: int, owner: str, lease_seconds: float) -> bool:
    """Heartbeat: push the lease forward if `owner` still holds it; False when it was lost."""
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.lease_owner == owner, Job.status == JobStatus.running)
        .values(lease_expires_at=utcnow() + timedelta(seconds=lease_seconds))
    )
    return bool(result.rowcount)


def release_job(session: Session, job_id: int, owner: str, delay_seconds: float = 0.0) -> bool:
    """Hand a held job back to the queue without counting the attempt; False if not held."""
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.lease_owner == owner, Job.status == JobStatus.running)
        .values(
            status=JobStatus.queued,
            lease_owner=None,
            lease_expires_at=None,
            attempts=Job.attempts - 1,
            run_after=utcnow() + timedelta(seconds=delay_seconds),
        )
    )
    return bool(result.rowcount)


def complete_job(
    session: Session, job_id: int, owner: str, result: dict[str, Any] | None = None
) -> Job:
    """Mark a held job done with its result (in the transaction that applied its effects)."""
    job = held_job(session, job_id, owner)
    job.status = JobStatus.done
    job.result = result
    job.lease_owner = None
    job.lease_expires_at = None
    job.finished_at = utcnow()
    session.flush()
    return job


def fail_job(
    session: Session,
    job_id: int,
    owner: str,
    error: str,
    *,
    retry_in_seconds: float | None = None,
) -> Job:
    """Record a failure. With retry_in_seconds (a transient error) the job is queued again unless
    out of attempts (then dead); without it (a decision, not a glitch) the job is failed for good.
    """
    job = held_job(session, job_id, owner)
    job.last_error = error[-10_000:]
    job.lease_owner = None
    job.lease_expires_at = None
    if retry_in_seconds is not None and job.attempts < job.max_attempts:
        job.status = JobStatus.queued
        job.run_after = utcnow() + timedelta(seconds=retry_in_seconds)
    else:
        job.status = JobStatus.dead if retry_in_seconds is not None else JobStatus.failed
        job.finished_at = utcnow()
    session.flush()
    return job
