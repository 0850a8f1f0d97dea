"""`ladder worker` as a process: SIGTERM finishes the job in hand, or releases it when the grace
runs out; either way nothing is half-applied. `--concurrency N` supervises N processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import func, select

from backend.db.models import Job, PolicyVersion, RunLoop

# Signal handling is the same code on every database; SQLite keeps these process tests quick.
pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]


def start_worker(settings, tmp_path: Path, *args: str, **env: str) -> subprocess.Popen:
    environment = {
        **{k: v for k, v in os.environ.items() if not k.startswith("LADDER_")},
        "DATABASE_URL": settings.sqlalchemy_url,
        "LADDER_DATA_DIR": str(settings.data_dir),
        "LADDER_WORKER_LEASE_SECONDS": "10",
        "LADDER_WORKER_POLL_SECONDS": "0.1",
        "LADDER_WORKER_SWEEP_SECONDS": "0.2",
        "LADDER_WORKER_TORCH_THREADS": "1",
        **env,
    }
    log = open(tmp_path / "worker.log", "ab")  # noqa: SIM115 - the child keeps it
    return subprocess.Popen(
        [sys.executable, "-m", "backend", "worker", *args],
        env=environment,
        stdout=log,
        stderr=subprocess.STDOUT,
    )


def run_to_the_end(db, run_id: int, worker: subprocess.Popen, timeout: float) -> None:
    """Wait until the run is done or failed, or the worker exits (at most `timeout` s); then
    stop the worker."""
    from backend.db.runs import get_run

    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and worker.poll() is None:
            with db.session(write=False) as session:
                if get_run(session, run_id).status in ("done", "failed"):
                    break
            time.sleep(0.5)
    finally:
        worker.terminate()
        worker.wait(timeout=60)


def start_job(db) -> Job | None:
    with db.session(write=False) as session:
        return session.scalars(select(Job).where(Job.kind == "start_run")).first()


def wait_until(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def applied(db) -> tuple[int, int]:
    with db.session(write=False) as session:
        return (
            session.scalar(select(func.count()).select_from(RunLoop)),
            session.scalar(select(func.count()).select_from(PolicyVersion)),
        )


def wait_until_start_run_is_held(db) -> None:
    wait_until(
        lambda: (j := start_job(db)) is not None and j.status == "running",
        60,
        "the worker to hold the start_run job",
    )


def test_sigterm_lets_the_job_in_hand_finish_then_the_worker_exits(
    db, settings, make_run, tmp_path
):
    make_run()
    worker = start_worker(settings, tmp_path, LADDER_WORKER_HOLD="start_run=2")
    try:
        wait_until_start_run_is_held(db)
        worker.send_signal(signal.SIGTERM)
        assert worker.wait(30) == 0
    finally:
        worker.kill()
    job = start_job(db)
    assert (job.status, job.attempts) == ("done", 1)
    assert applied(db) == (1, 1)  # the run's loop state and its untrained policy
    with db.session(write=False) as session:  # and nothing after it was started
        assert (
            session.scalar(
                select(func.count())
                .select_from(Job)
                .where(Job.status != "queued", Job.kind != "start_run")
            )
            == 0
        )


def test_sigterm_past_the_grace_releases_the_job_and_applies_nothing(
    db, settings, make_run, tmp_path
):
    make_run()
    worker = start_worker(
        settings, tmp_path, LADDER_WORKER_HOLD="start_run=60", LADDER_WORKER_GRACE_SECONDS="0.5"
    )
    try:
        wait_until_start_run_is_held(db)
        worker.send_signal(signal.SIGTERM)
        assert worker.wait(15) == 0
    finally:
        worker.kill()
    job = start_job(db)
    assert (job.status, job.attempts, job.lease_owner) == ("queued", 0, None)
    assert applied(db) == (0, 0)


def test_concurrency_supervises_processes_and_passes_sigterm_on(db, settings, tmp_path):
    supervisor = start_worker(settings, tmp_path, "--concurrency", "2")
    try:
        wait_until(
            lambda: (tmp_path / "worker.log").read_text().count(" on ") >= 2,
            60,
            "two worker processes to start",
        )
        supervisor.send_signal(signal.SIGTERM)
        assert supervisor.wait(30) == 0
    finally:
        supervisor.kill()
    log = (tmp_path / "worker.log").read_text()
    assert log.count("stopped after") == 2


def test_a_bad_concurrency_is_a_one_line_error(settings, tmp_path):
    worker = start_worker(settings, tmp_path, "--concurrency", "0")
    assert worker.wait(60) == 2
    assert "--concurrency must be >= 1" in (tmp_path / "worker.log").read_text()
