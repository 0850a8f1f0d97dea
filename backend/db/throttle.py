"""Failed sign-ins counted in the database, so every server process shares one count.

A row per key (per client IP, and per username at an IP) holds the failures in the current
window and, once too many, the time the key is locked out until. Times are Unix seconds (wall
clock: the only clock processes on several machines share). Each failure is one upsert; a check
is one indexed read.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from sqlalchemy import Connection

from backend.db.session import run_sql


def locked_for(connection: Connection, keys: Sequence[str], now: float | None = None) -> float:
    """Seconds until every one of `keys` may try again (0: now)."""
    now = time.time() if now is None else now
    marks = ", ".join("?" * len(keys))
    (until,) = run_sql(
        connection,
        f"SELECT MAX(locked_until) FROM login_failures WHERE throttle_key IN ({marks})",
        tuple(keys),
    ).fetchone()
    return max(float(until or 0.0) - now, 0.0)


def record_failure(
    connection: Connection,
    key: str,
    max_failures: int,
    window_s: float,
    lockout_s: float,
    now: float | None = None,
) -> None:
    """Count one failure for `key`; at `max_failures` within `window_s`, lock it `lockout_s`."""
    now = time.time() if now is None else now
    start = now - window_s
    run_sql(
        connection,
        "INSERT INTO login_failures (throttle_key, failures, window_started, locked_until)"
        " VALUES (?, 1, ?, 0) ON CONFLICT (throttle_key) DO UPDATE SET"
        " failures = CASE WHEN login_failures.window_started < ? THEN 1"
        " ELSE login_failures.failures + 1 END,"
        " window_started = CASE WHEN login_failures.window_started < ? THEN ?"
        " ELSE login_failures.window_started END",
        (key, now, start, start, now),
    )
    run_sql(
        connection,
        "UPDATE login_failures SET locked_until = ?, failures = 0, window_started = ?"
        " WHERE throttle_key = ? AND failures >= ?",
        (now + lockout_s, now, key, max_failures),
    )


def forget(connection: Connection, keys: Sequence[str]) -> None:
    """Clear `keys` (a successful sign-in clears its own username's count)."""
    marks = ", ".join("?" * len(keys))
    run_sql(connection, f"DELETE FROM login_failures WHERE throttle_key IN ({marks})", tuple(keys))


def prune(connection: Connection, window_s: float, now: float | None = None) -> None:
    """Drop rows that neither lock anything nor count in a window any more."""
    now = time.time() if now is None else now
    run_sql(
        connection,
        "DELETE FROM login_failures WHERE locked_until < ? AND window_started < ?",
        (now, now - window_s),
    )
