"""The worker's job queue (backend.db.jobs, the SQL the worker runs) on both backends: idempotent
enqueue, leases, renewal and release, fencing, retries, dead jobs, and concurrent claims that never
share a job."""

from __future__ import annotations

import threading
from datetime import timedelta

import pytest
from sqlalchemy import select

from backend.db.base import utcnow
from backend.db.jobs import (
    LeaseLost,
    claim_job,
    complete_job,
    enqueue_job,
    fail_job,
    failed_jobs,
    held_job,
    job_with_key,
    release_job,
    renew_lease,
)
from backend.db.models import Job, RunStatus
from backend.db.online import ACTIVE_RUN_STATUSES
from backend.db.session import Database


def test_enqueue_is_idempotent_by_key(world):
    run_id = world.run()
    with world.db.session() as session:
        first = enqueue_job(session, "rollout", {"round": 0}, run_id=run_id, idempotency_key="r0")
        again = enqueue_job(session, "rollout", {"round": 99}, run_id=run_id, idempotency_key="r0")
        assert again.id == first.id and again.payload == {"round": 0}
        enqueue_job(session, "train", run_id=run_id)
    with world.db.session(write=False) as session:
        jobs = session.scalars(select(Job).where(Job.run_id == run_id).order_by(Job.id))
        assert [j.kind for j in jobs] == ["rollout", "train"]


def test_a_claimed_job_is_invisible_until_its_lease_runs_out(world):
    with world.db.session() as session:
        job_id = enqueue_job(session, "train").id
    with world.db.session() as session:
        job = claim_job(session, "w1", 60)
        assert (job.id, job.status, job.attempts, job.lease_owner) == (job_id, "running", 1, "w1")
    with world.db.session() as session:
        assert claim_job(session, "w2", 60) is None
    later = utcnow() + timedelta(seconds=61)
    with world.db.session() as session:
        retried = claim_job(session, "w2", 60, now=later)
        assert (retried.id, retried.attempts, retried.lease_owner) == (job_id, 2, "w2")


def test_only_the_lease_holder_may_renew_or_finish_a_job(world):
    with world.db.session() as session:
        job_id = enqueue_job(session, "train").id
    with world.db.session() as session:
        claim_job(session, "w1", 60)
    with pytest.raises(LeaseLost), world.db.session() as session:
        complete_job(session, job_id, "someone else")
    with world.db.session() as session:
        assert renew_lease(session, job_id, "someone else", 120) is False
        assert renew_lease(session, job_id, "w1", 120) is True
        assert held_job(session, job_id, "w1").lease_expires_at > utcnow() + timedelta(seconds=60)
        done = complete_job(session, job_id, "w1", {"ok": True})
        assert done.status == "done" and done.result == {"ok": True} and done.lease_owner is None
    with pytest.raises(LeaseLost), world.db.session() as session:
        complete_job(session, job_id, "w1")
    with world.db.session() as session:
        assert renew_lease(session, job_id, "w1", 120) is False


def test_a_released_job_is_queued_again_without_losing_an_attempt(world):
    with world.db.session() as session:
        job_id = enqueue_job(session, "rollout").id
    with world.db.session() as session:
        claim_job(session, "w1", 60)
    with world.db.session() as session:
        assert release_job(session, job_id, "w2") is False  # not w2's to release
        assert release_job(session, job_id, "w1", delay_seconds=30) is True
        assert release_job(session, job_id, "w1") is False  # already back in the queue
    with world.db.session() as session:
        assert claim_job(session, "w2", 60) is None  # not due for 30 s
    with world.db.session() as session:
        again = claim_job(session, "w2", 60, now=utcnow() + timedelta(seconds=31))
        assert (again.id, again.attempts, again.lease_owner) == (job_id, 1, "w2")


def test_transient_failures_retry_later_and_run_out_into_dead(world):
    with world.db.session() as session:
        job_id = enqueue_job(session, "evaluate", max_attempts=2).id
    with world.db.session() as session:
        claim_job(session, "w1", 60)
        job = fail_job(session, job_id, "w1", "network blip", retry_in_seconds=30)
        assert job.status == "queued" and job.last_error == "network blip"
    with world.db.session() as session:
        assert claim_job(session, "w1", 60) is None  # not due yet
    with world.db.session() as session:
        claim_job(session, "w1", 60, now=utcnow() + timedelta(seconds=31))
        assert fail_job(session, job_id, "w1", "again", retry_in_seconds=30).status == "dead"


def test_a_decision_fails_the_job_for_good(world):
    with world.db.session() as session:
        job_id = enqueue_job(session, "evaluate").id
    with world.db.session() as session:
        claim_job(session, "w1", 60)
        assert fail_job(session, job_id, "w1", "bad run settings").status == "failed"


def test_a_key_finds_its_job_and_failed_jobs_are_listed_while_their_run_is_active(world):
    run_id = world.run()
    with world.db.session() as session:
        job_id = enqueue_job(session, "start_run", run_id=run_id, idempotency_key="start").id
        enqueue_job(session, "rollout", run_id=run_id)
    with world.db.session() as session:
        assert job_with_key(session, "start").id == job_id
        assert job_with_key(session, "other") is None
        claim_job(session, "w1", 60)
        fail_job(session, job_id, "w1", "bad run settings")
    with world.db.session() as session:
        assert [
            (r.run_id, r.id, r.kind, r.status, r.last_error)
            for r in failed_jobs(session, ACTIVE_RUN_STATUSES)
        ] == [(run_id, job_id, "start_run", "failed", "bad run settings")]
        assert failed_jobs(session, [RunStatus.done]) == []


def test_a_job_whose_workers_keep_dying_becomes_dead(world):
    with world.db.session() as session:
        enqueue_job(session, "rollout", max_attempts=2)
    now = utcnow()
    for attempt in range(2):
        with world.db.session() as session:
            assert claim_job(session, f"w{attempt}", 10, now=now) is not None
        now += timedelta(seconds=11)
    with world.db.session() as session:
        assert claim_job(session, "w9", 10, now=now) is None
    with world.db.session(write=False) as session:
        assert session.scalars(select(Job)).one().status == "dead"


def test_concurrent_claims_never_take_the_same_job(world, db_url):
    with world.db.session() as session:
        for i in range(20):
            enqueue_job(session, "rollout", {"i": i})
    databases = [Database(db_url) for _ in range(4)]  # as if four worker processes
    claimed: list[int] = []
    lock = threading.Lock()
    barrier = threading.Barrier(len(databases))

    def work(db: Database, name: str) -> None:
        barrier.wait()
        while True:
            with db.session() as session:
                job = claim_job(session, name, 60)
                if job is None:
                    return
                with lock:
                    claimed.append(job.id)

    threads = [threading.Thread(target=work, args=(db, f"w{i}")) for i, db in enumerate(databases)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    for db in databases:
        db.dispose()
    assert sorted(claimed) == sorted(set(claimed)) and len(claimed) == 20
