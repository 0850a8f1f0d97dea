"""Transactions from async routes: on the event loop where SQLite lets them run at once.

SQLite has one writer at a time, so a thread pool buys the hot labelling routes no parallelism,
only a thread hop and GIL hand-offs that cost more than their ~1 ms transaction
(`benchmarks/api.py`: 1.3-1.6 ms of server CPU per take + submit). When the write lock is free
the transaction runs right where it is asked for; when it is held (a request in the pool, or
another process such as the worker) it waits in the thread pool, so the loop never blocks on a
lock. Reads in WAL mode wait for no one, so on SQLite they always run in place. PostgreSQL's
statements wait on the network, so there both go to the thread pool.

Running in place also keeps Python work out of other threads while the loop is inside SQLite:
every statement step releases the GIL, and winning it back from a busy thread takes up to the
5 ms switch interval (a people-cache refresh in the pool stalled submissions by 100-200 ms).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import TypeVar

from sqlalchemy import Connection
from starlette.concurrency import run_in_threadpool

from backend.db.session import Database, WriteLockBusy

T = TypeVar("T")


def _in_transaction(db: Database, work: Callable[[Connection], T], write: bool) -> T:
    with db.connection(write=write) as connection:
        return work(connection)


async def write_transaction(db: Database, work: Callable[[Connection], T]) -> T:
    """`work(connection)` in one write transaction (Database.connection()): committed when it
    returns, rolled back if it raises."""
    if db.is_sqlite:
        with contextlib.suppress(WriteLockBusy):  # taken: wait for it in the pool below
            return db.try_write_now(work)
    return await run_in_threadpool(_in_transaction, db, work, True)


async def read_transaction(db: Database, work: Callable[[Connection], T]) -> T:
    """`work(connection)` in one read-only transaction."""
    if db.is_sqlite:
        return _in_transaction(db, work, False)
    return await run_in_threadpool(_in_transaction, db, work, False)
