"""The job loop: claim a job with a lease, keep the lease alive, run its handler, finish or retry.

Guarantees, whatever happens to the process:

- A job's effects are applied in one transaction, which also marks the job done; that
  transaction first re-reads the job row (locked on PostgreSQL) and goes on only if this worker
  still holds the lease (fencing). A worker that lost its lease, because it stalled past it and
  someone else claimed the job, applies nothing.
- A heartbeat thread renews the lease while the handler computes, with a conditional update that
  also tells the worker when the lease was lost.
- A failed job is queued again with exponential backoff, its traceback in the job's record
  (`last_error`): an exception in a handler is a bug or a glitch, whatever its type. Only
  FinalFailure, which a handler raises for a decision (the run's settings do not validate), fails
  the job and its run at once. After its last attempt a job is dead, its run failed, and both are
  visible to admins (GET /api/v1/jobs?status=dead, the run's `error`).
- A full disk (backend.storage.is_storage_full: ENOSPC from a frame or policy file, the database
  out of space) is the machine's state, not the job's failing: the job goes back to the queue
  without spending an attempt, after a delay that doubles while the disk stays full (retry base
  to retry max), so a run waits out a full data folder instead of failing.
- SIGTERM (or SIGINT): the job in hand is finished, or released for another worker after
  `grace_seconds` (or at a second signal); since effects are one transaction, a released or
  killed job leaves nothing half-applied. kill -9: the lease runs out and another worker retries.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import time
import traceback
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from types import FrameType
from typing import Any

from sqlalchemy.orm import Session

from backend import metrics
from backend.db.errors import Conflict
from backend.db.jobs import (
    LeaseLost,
    claim_job,
    complete_job,
    fail_job,
    held_job,
    release_job,
    renew_lease,
)
from backend.db.models import JobStatus, RunStatus
from backend.db.online import TERMINAL_RUN_STATUSES, lock_run
from backend.db.session import Database
from backend.settings import Settings
from backend.storage import is_storage_full
from worker.settings import WorkerSettings

log = logging.getLogger("ladder.worker")


__all__ = ["Deferred", "FinalFailure", "JobContext", "LeaseLost", "Worker"]


class FinalFailure(Exception):
    """A decision, not a glitch: the job fails at once, its run with it; retrying cannot help."""


class Deferred(Exception):
    """Not now (the run is paused): release the job for later without counting an attempt."""

    def __init__(self, reason: str, delay_seconds: float = 2.0):
        super().__init__(reason)
        self.delay_seconds = delay_seconds


def worker_name() -> str:
    """host:pid:random, the lease owner written on the jobs this worker holds."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def fail_run(session: Session, run_id: int | None, error: str) -> None:
    """Mark the run failed with `error`, unless it already finished."""
    if run_id is None:
        return
    run = lock_run(session, run_id)
    if run.status not in TERMINAL_RUN_STATUSES:
        run.status = RunStatus.failed
        run.error = error[-2000:]
        session.flush()


@dataclass
class JobContext:
    """What a handler gets: the job, the worker's resources, and `commit()` for its effects."""

    worker: Worker
    job_id: int
    kind: str
    payload: dict[str, Any]
    run_id: int | None
    attempts: int
    result: dict[str, Any] = field(default_factory=dict)
    committed: bool = False

    @property
    def db(self) -> Database:
        return self.worker.db

    @property
    def settings(self) -> Settings:
        return self.worker.settings

    @property
    def worker_settings(self) -> WorkerSettings:
        return self.worker.worker_settings

    @contextmanager
    def commit(self) -> Iterator[Session]:
        """The job's one write transaction: fenced by the lease, and it marks the job done.

        Everything written inside is committed together with the job's completion, or (on any
        exception, a lost lease included) not at all.
        """
        if self.committed:
            raise RuntimeError(f"job {self.job_id} already committed its effects")
        hold = self.worker_settings.holds.get(self.kind)
        if hold:
            log.warning("job %s (%s): holding %.1fs before commit", self.job_id, self.kind, hold)
            time.sleep(hold)
        with self.db.session() as session:
            held_job(session, self.job_id, self.worker.name)  # fencing, before any effect
            yield session
            complete_job(session, self.job_id, self.worker.name, dict(self.result))
            self.committed = True


Handler = Callable[[JobContext], None]


class _Heartbeat(threading.Thread):
    def __init__(self, worker: Worker, ctx: JobContext):
        super().__init__(name=f"heartbeat-{ctx.job_id}", daemon=True)
        self.worker, self.ctx, self.job_id = worker, ctx, ctx.job_id
        self.stop_event = threading.Event()
        self.lost = threading.Event()

    def run(self) -> None:
        ws = self.worker.worker_settings
        while not self.stop_event.wait(ws.heartbeat_interval):
            try:
                with self.worker.db.session() as session:
                    held = renew_lease(session, self.job_id, self.worker.name, ws.lease_seconds)
            except Exception as exc:  # a database hiccup: try again at the next beat
                log.warning("heartbeat for job %s failed: %s", self.job_id, exc)
                continue
            if not held:
                if self.ctx.committed or self.stop_event.is_set():
                    return  # the job was finished meanwhile: its lease is gone by design
                log.warning("job %s: lease lost", self.job_id)
                self.lost.set()
                return


class Worker:
    """One job loop. `run()` until stopped; `run_once()` claims and processes at most one job.

    `handlers` maps a job kind to its handler and `sweep` runs every `sweep_seconds` (the online
    runs' are worker.handlers.HANDLERS and worker.handlers.Sweep()).
    """

    def __init__(
        self,
        db: Database,
        settings: Settings,
        worker_settings: WorkerSettings | None = None,
        *,
        handlers: dict[str, Handler],
        sweep: Callable[[Worker], None],
        name: str | None = None,
    ):
        self.db = db
        self.settings = settings
        self.worker_settings = worker_settings or WorkerSettings()
        self.handlers = handlers
        self.sweep = sweep
        self.name = name or worker_name()
        self.stopping = threading.Event()
        self._last_sweep = 0.0
        self._in_hand: int | None = None
        self._in_hand_lock = threading.Lock()
        self.processed = 0
        self._outage_delay = 1.0
        self._storage_full_delay = 0.0  # 0: the last job did not meet a full disk

    # -- the loop ------------------------------------------------------------------------------

    def run(self, *, idle_exit_seconds: float | None = None, max_jobs: int | None = None) -> int:
        """Process jobs until stop() (or a signal), `max_jobs` jobs, or `idle_exit_seconds`
        without work; returns how many jobs were processed."""
        idle_since = time.monotonic()
        while not self.stopping.is_set():
            if max_jobs is not None and self.processed >= max_jobs:
                break
            try:
                worked = self.run_once()
            except Exception:  # the database went away, say: wait, then try again
                log.exception("claiming a job failed; retrying in %.0fs", self._outage_delay)
                self.stopping.wait(self._outage_delay)
                self._outage_delay = min(self._outage_delay * 2, 30.0)
                continue
            self._outage_delay = 1.0
            if worked:
                idle_since = time.monotonic()
                continue
            if idle_exit_seconds is not None and time.monotonic() - idle_since > idle_exit_seconds:
                break
            self.stopping.wait(self.worker_settings.poll_seconds)
        return self.processed

    def run_once(self) -> bool:
        """Sweep when due, then claim and process one job; False when there was none."""
        now = time.monotonic()
        if now - self._last_sweep >= self.worker_settings.sweep_seconds:
            self._last_sweep = now
            try:
                self.sweep(self)
            except Exception:
                log.exception("sweep failed; trying again at the next one")
        kinds = list(self.handlers)
        with self.db.session() as session:
            job = claim_job(session, self.name, self.worker_settings.lease_seconds, kinds=kinds)
            if job is None:
                return False
            if self.stopping.is_set():  # a signal came while claiming: hand it straight back
                release_job(session, job.id, self.name)
                return False
            ctx = JobContext(
                worker=self,
                job_id=job.id,
                kind=job.kind,
                payload=dict(job.payload or {}),
                run_id=job.run_id,
                attempts=job.attempts,
            )
        self.process(ctx)
        return True

    def process(self, ctx: JobContext) -> None:
        """Run a claimed job's handler under a heartbeat, then settle the job."""
        with self._in_hand_lock:
            self._in_hand = ctx.job_id
        beat = _Heartbeat(self, ctx)
        beat.start()
        started = time.monotonic()
        outcome = "done"
        try:
            self.handlers[ctx.kind](ctx)
            if not ctx.committed:
                with ctx.commit():
                    pass
            self._storage_full_delay = 0.0
            log.info(
                "job %s %s done in %.2fs %s",
                ctx.job_id,
                ctx.kind,
                time.monotonic() - started,
                ctx.result or "",
            )
        except LeaseLost as exc:
            outcome = "lease_lost"
            log.warning("%s", exc)
        except Deferred as exc:
            outcome = "deferred"
            with self.db.session() as session:
                release_job(session, ctx.job_id, self.name, exc.delay_seconds)
        except Exception as exc:
            if is_storage_full(exc):
                outcome = "deferred"
                self._defer_for_storage(ctx, exc)
            else:
                outcome = self._settle_failure(ctx, exc)
        finally:
            metrics.job_finished(
                ctx.kind, outcome, time.monotonic() - started, ctx.payload, ctx.result
            )
            beat.stop_event.set()
            with self._in_hand_lock:
                self._in_hand = None
            self.processed += 1

    def _defer_for_storage(self, ctx: JobContext, exc: Exception) -> None:
        """Storage full: queue the job again later without spending its attempt."""
        settings = self.worker_settings
        self._storage_full_delay = min(
            max(self._storage_full_delay * 2, settings.retry_base_seconds),
            settings.retry_max_seconds,
        )
        log.error(
            "job %s %s: storage full (%s); queued again in %.1fs, the attempt not counted",
            ctx.job_id, ctx.kind, exc, self._storage_full_delay,
        )  # fmt: skip
        with self.db.session() as session:  # on a full SQLite disk this fails too: the lease
            release_job(session, ctx.job_id, self.name, self._storage_full_delay)  # runs out

    def _settle_failure(self, ctx: JobContext, exc: Exception) -> str:
        """Record the failure; "dead" when the job will not run again, else "failed"."""
        final = isinstance(exc, FinalFailure)
        if final:  # its message says what was decided; a traceback would say nothing more
            error = record = str(exc)
        else:
            error = "".join(traceback.format_exception_only(type(exc), exc)).strip()
            record = "".join(traceback.format_exception(exc)).strip()
        log.error("job %s %s attempt %s failed: %s", ctx.job_id, ctx.kind, ctx.attempts, record)
        retry = None if final else self.worker_settings.retry_delay(ctx.attempts)
        outcome = "dead" if final else "failed"
        try:
            with self.db.session() as session:
                job = fail_job(session, ctx.job_id, self.name, record, retry_in_seconds=retry)
                if job.status in (JobStatus.dead, JobStatus.failed):
                    outcome = "dead"
                    fail_run(
                        session,
                        job.run_id,
                        f"{job.kind} job {job.id} {job.status} after {job.attempts} attempt(s): "
                        f"{error}",
                    )
        except Conflict:
            log.warning("job %s: lease lost before its failure was recorded", ctx.job_id)
        return outcome

    # -- stopping ------------------------------------------------------------------------------

    def stop(self) -> None:
        """Finish the job in hand, then leave the loop."""
        self.stopping.set()

    def release_in_hand(self) -> bool:
        """Give the job in hand back to the queue now (it is retried without losing an attempt)."""
        with self._in_hand_lock:
            job_id = self._in_hand
        if job_id is None:
            return False
        with self.db.session() as session:
            released = release_job(session, job_id, self.name)
        if released:
            log.warning("job %s released to the queue", job_id)
        return released

    def install_signal_handlers(self) -> None:
        """SIGTERM/SIGINT: finish the job in hand (within grace_seconds), then exit; a second
        signal, or the grace running out, releases the job and exits at once."""

        def release_and_exit() -> None:
            self.release_in_hand()
            logging.shutdown()
            os._exit(0)

        def on_signal(signum: int, _frame: FrameType | None) -> None:
            if self.stopping.is_set():
                release_and_exit()
            log.warning(
                "signal %s: finishing the job in hand (at most %.0fs), then stopping",
                signal.Signals(signum).name,
                self.worker_settings.grace_seconds,
            )
            self.stopping.set()

            def grace() -> None:
                deadline = time.monotonic() + self.worker_settings.grace_seconds
                while time.monotonic() < deadline:
                    with self._in_hand_lock:
                        if self._in_hand is None:
                            return
                    time.sleep(0.1)
                release_and_exit()

            threading.Thread(target=grace, name="grace", daemon=True).start()

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
