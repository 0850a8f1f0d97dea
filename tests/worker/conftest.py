"""Fixtures of the worker tests: runs and workers with short leases, on this test's `settings` and
`db` (tests/conftest.py: a clean database on SQLite, and on PostgreSQL under the `postgres`
marker)."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from backend.db.runs import create_run
from backend.db.schemas import RunCreate
from backend.db.session import Database
from backend.settings import Settings
from worker.handlers import HANDLERS, Sweep
from worker.loop import Worker
from worker.settings import WorkerSettings

# A run small enough to go from start to done in seconds: two analytical demonstrations in one
# round, two training iterations a round, one test configuration per evaluation.
TINY_SETTINGS = {
    "min_iterations": 2,
    "max_iterations": 2,
    "batch_size": 16,
    "eval_configs": 1,
    "clutter": [0, 2],
}


@pytest.fixture
def make_worker(db: Database, settings: Settings) -> Callable[..., Worker]:
    """A worker on the test database: short leases and polls; keyword args override
    WorkerSettings, `handlers=` and `sweep=` replace the real ones."""

    def make(handlers=None, sweep=None, name=None, **overrides) -> Worker:
        values = {
            "lease_seconds": 2.0,
            "heartbeat_seconds": 0.3,
            "poll_seconds": 0.05,
            "sweep_seconds": 0.1,
            "retry_base_seconds": 0.05,
            "retry_max_seconds": 0.2,
        }
        values.update(overrides)
        return Worker(
            db,
            settings,
            WorkerSettings(**values),
            handlers=HANDLERS if handlers is None else handlers,
            sweep=Sweep() if sweep is None else sweep,
            name=name,
        )

    return make


@pytest.fixture
def make_run(db: Database) -> Callable[..., int]:
    """Create a run (tiny by default) and return its id."""

    def make(**fields) -> int:
        body = {
            "name": "worker test",
            "tiers": [{"tier": "analytical", "demos": 2}],
            "rollouts_per_round": 2,
            "epsilon": 0.0,
            "max_rounds_per_tier": 2,
            **TINY_SETTINGS,
        }
        body.update(fields)
        with db.session() as session:
            return create_run(session, RunCreate(**body)).id

    return make
