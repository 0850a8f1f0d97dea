"""The job loop: leases, heartbeats, fencing, retries with backoff, dead jobs, pause and cancel."""

from __future__ import annotations

import threading
import time

import pytest
from sqlalchemy import select

from backend.db.jobs import claim_job, enqueue_job
from backend.db.models import Job
from backend.db.online import cancel_run, pause_run, resume_run
from backend.db.runs import get_run
from worker.loop import FinalFailure, JobContext, LeaseLost, Worker


def no_sweep(_worker: Worker) -> None:
    """The tests enqueue their own jobs."""


def enqueue(db, kind: str, run_id: int | None = None, **payload) -> int:
    with db.session() as session:
        return enqueue_job(session, kind, payload, run_id=run_id, max_attempts=3).id


def job(db, job_id: int) -> Job:
    with db.session(write=False) as session:
        return session.get(Job, job_id)


def effect_handler(ctx: JobContext) -> None:
    """A job whose one effect is a marker job keyed by the job: visible if applied, never twice."""
    time.sleep(float(ctx.payload.get("work_seconds", 0.0)))
    with ctx.commit() as session:
        key = f"effect:{ctx.job_id}"
        enqueue_job(session, "marker", {"by": ctx.worker.name}, idempotency_key=key)
        ctx.result = {"by": ctx.worker.name}


def markers(db) -> list[Job]:
    with db.session(write=False) as session:
        return list(session.scalars(select(Job).where(Job.kind == "marker")))


def test_a_job_runs_once_and_is_done_with_its_result(db, make_worker):
    worker = make_worker(handlers={"effect": effect_handler}, sweep=no_sweep, name="w1")
    job_id = enqueue(db, "effect")
    assert worker.run_once() is True
    assert worker.run_once() is False  # nothing left
    done = job(db, job_id)
    assert (done.status, done.attempts, done.result) == ("done", 1, {"by": "w1"})
    assert done.lease_owner is None and done.finished_at is not None
    assert len(markers(db)) == 1


def test_a_worker_that_lost_its_lease_applies_nothing(db, make_worker):
    """Fencing: A's lease runs out while it computes; B claims and finishes the job; A's commit
    is refused and its effect never lands."""
    a = make_worker(
        handlers={"effect": effect_handler},
        sweep=no_sweep,
        name="a",
        lease_seconds=0.3,
        heartbeat_seconds=30,
    )
    b = make_worker(handlers={"effect": effect_handler}, sweep=no_sweep, name="b")
    job_id = enqueue(db, "effect", work_seconds=1.0)
    with db.session() as session:
        claimed = claim_job(session, "a", 0.3)
        ctx = JobContext(a, claimed.id, claimed.kind, dict(claimed.payload), None, 1)
    time.sleep(0.4)  # A stalls past its lease
    assert b.run_once() is True
    with pytest.raises(LeaseLost):
        effect_handler(ctx)
    final = job(db, job_id)
    assert (final.status, final.attempts, final.result) == ("done", 2, {"by": "b"})
    assert [m.payload["by"] for m in markers(db)] == ["b"]


def test_the_heartbeat_keeps_a_long_jobs_lease(db, make_worker):
    """The job outlives its lease several times over, yet no other worker can take it."""
    a = make_worker(
        handlers={"effect": effect_handler},
        sweep=no_sweep,
        name="a",
        lease_seconds=0.4,
        heartbeat_seconds=0.1,
    )
    b = make_worker(handlers={"effect": effect_handler}, sweep=no_sweep, name="b")
    job_id = enqueue(db, "effect", work_seconds=1.5)
    thread = threading.Thread(target=a.run_once)
    thread.start()
    stolen = []
    while thread.is_alive():
        stolen.append(b.run_once())
        time.sleep(0.05)
    thread.join()
    assert not any(stolen)
    final = job(db, job_id)
    assert (final.status, final.attempts, final.result) == ("done", 1, {"by": "a"})


def test_a_failing_job_is_retried_with_backoff_then_dead_and_its_run_failed(
    db, make_worker, make_run
):
    run_id = make_run()
    seen: list[float] = []

    def flaky(ctx: JobContext) -> None:
        seen.append(time.monotonic())
        raise RuntimeError("the network is down")

    worker = make_worker(
        handlers={"flaky": flaky}, sweep=no_sweep, retry_base_seconds=0.2, retry_max_seconds=5
    )
    job_id = enqueue(db, "flaky", run_id=run_id)
    deadline = time.monotonic() + 10
    while job(db, job_id).status != "dead" and time.monotonic() < deadline:
        worker.run_once()
        time.sleep(0.02)
    final = job(db, job_id)
    assert final.status == "dead" and final.attempts == 3
    assert "the network is down" in final.last_error
    gaps = [b - a for a, b in zip(seen, seen[1:], strict=False)]
    assert gaps[0] >= 0.2 and gaps[1] >= 0.4  # exponential: base, then twice the base
    with db.session(write=False) as session:
        run = get_run(session, run_id)
        assert run.status == "failed"
        assert f"flaky job {job_id} dead after 3 attempt(s)" in run.error


def test_a_full_disk_is_waited_out_without_spending_attempts(db, make_worker, make_run):
    """ENOSPC while storing frames is the machine's state: a run whose data folder stays full
    longer than the retries last must not fail (it did: dead after max_attempts)."""
    import errno

    run_id = make_run()
    failures = {"left": 6}  # more than the job's 3 attempts

    def store_frames(ctx: JobContext) -> None:
        if failures["left"] > 0:
            failures["left"] -= 1
            raise OSError(errno.ENOSPC, "No space left on device")
        effect_handler(ctx)

    worker = make_worker(
        handlers={"store": store_frames}, sweep=no_sweep, retry_base_seconds=0.01,
        retry_max_seconds=0.05,
    )  # fmt: skip
    job_id = enqueue(db, "store", run_id=run_id)
    deadline = time.monotonic() + 10
    while job(db, job_id).status not in ("done", "dead") and time.monotonic() < deadline:
        worker.run_once()
        time.sleep(0.02)
    final = job(db, job_id)
    assert (final.status, final.attempts) == ("done", 1)
    assert failures["left"] == 0 and len(markers(db)) == 1
    with db.session(write=False) as session:
        assert get_run(session, run_id).status != "failed"


def test_a_bug_in_a_handler_is_retried_with_its_traceback_in_the_jobs_record(
    db, make_worker, make_run
):
    # A ValueError from deep in a handler (a shape error, a bad seed) is a bug, not a decision.
    run_id = make_run()

    def shapes_disagree(ctx: JobContext) -> None:
        import numpy as np

        np.zeros((3, 4)) @ np.zeros((5, 4))

    worker = make_worker(handlers={"buggy": shapes_disagree}, sweep=no_sweep)
    job_id = enqueue(db, "buggy", run_id=run_id)
    worker.run_once()
    retried = job(db, job_id)
    assert (retried.status, retried.attempts) == ("queued", 1)
    assert "Traceback (most recent call last)" in retried.last_error
    assert "in shapes_disagree" in retried.last_error and "ValueError" in retried.last_error
    with db.session(write=False) as session:
        assert get_run(session, run_id).status == "pending"


def test_only_a_final_failure_is_final(db, make_worker, make_run):
    run_id = make_run()

    def refuse(ctx: JobContext) -> None:
        raise FinalFailure("run has a bad setting: eval_configs must be 1-20, got 0")

    worker = make_worker(handlers={"refuse": refuse}, sweep=no_sweep)
    job_id = enqueue(db, "refuse", run_id=run_id)
    worker.run_once()
    final = job(db, job_id)
    assert (final.status, final.attempts) == ("failed", 1)
    with db.session(write=False) as session:
        assert "eval_configs" in get_run(session, run_id).error
        assert get_run(session, run_id).status == "failed"


def test_a_paused_run_defers_its_jobs_without_spending_attempts(db, make_worker, make_run):
    run_id = make_run()
    worker = make_worker(sweep=no_sweep)  # the real handlers
    with db.session() as session:
        pause_run(session, run_id)
        job_id = enqueue_job(session, "start_run", {}, run_id=run_id).id
    worker.run_once()
    deferred = job(db, job_id)
    assert (deferred.status, deferred.attempts) == ("queued", 0)
    assert deferred.run_after > deferred.created_at
    with db.session() as session:
        assert resume_run(session, run_id).status == "pending"  # not started yet
        session.get(Job, job_id).run_after = deferred.created_at
    assert worker.run_once() is True
    assert job(db, job_id).status == "done"
    with db.session(write=False) as session:
        assert get_run(session, run_id).status == "running"


def test_a_cancelled_runs_jobs_are_skipped(db, make_worker, make_run):
    run_id = make_run()
    worker = make_worker(sweep=no_sweep)
    with db.session() as session:
        cancel_run(session, run_id)
        job_id = enqueue_job(session, "start_run", {}, run_id=run_id).id
    worker.run_once()
    skipped = job(db, job_id)
    assert skipped.status == "done" and "cancelled" in skipped.result["skipped"]
    with db.session(write=False) as session:
        assert get_run(session, run_id).status == "cancelled"


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)  # only for its settings
def test_a_database_outage_is_waited_out_not_fatal(settings, caplog):
    from backend.db.session import Database
    from worker.settings import WorkerSettings

    unreachable = Database("postgresql+psycopg://nobody@127.0.0.1:9/nothing")
    worker = Worker(
        unreachable, settings, WorkerSettings(poll_seconds=0.05), handlers={}, sweep=no_sweep
    )
    threading.Timer(1.5, worker.stop).start()
    try:
        assert worker.run() == 0  # returns when stopped, having retried instead of crashing
    finally:
        unreachable.dispose()
    assert "claiming a job failed" in caplog.text
