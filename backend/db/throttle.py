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

from backend.db.session import statement

_LOCKED_UNTIL = statement(
    "SELECT MAX(locked_until) FROM login_failures WHERE throttle_key IN :keys", expanding="keys"
)
_COUNT_FAILURE = statement(
    "INSERT INTO login_failures (throttle_key, failures, window_started, locked_until)"
    " VALUES (:key, 1, :now, 0) ON CONFLICT (throttle_key) DO UPDATE SET"
    " failures = CASE WHEN login_failures.window_started < :start THEN 1"
    " ELSE login_failures.failures + 1 END,"
    " window_started = CASE WHEN login_failures.window_started < :start THEN :now"
    " ELSE login_failures.window_started END"
)
_LOCK_OUT = statement(
    "UPDATE login_failures SET locked_until = :until, failures = 0, window_started = :now"
    " WHERE throttle_key = :key AND failures >= :max_failures"
)
_FORGET = statement("DELETE FROM login_failures WHERE throttle_key IN :keys", expanding="keys")
_PRUNE = statement(
    "DELETE FROM login_failures WHERE locked_until < :now AND window_started < :start"
)


def locked_for(connection: Connection, keys: Sequence[str], now: float | None = None) -> float:
    """Seconds until every one of `keys` may try again (0: now)."""
    now = time.time() if now is None else now
    until = connection.execute(_LOCKED_UNTIL, {"keys": list(keys)}).scalar()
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
    connection.execute(_COUNT_FAILURE, {"key": key, "now": now, "start": start})
    connection.execute(
        _LOCK_OUT,
        {"until": now + lockout_s, "now": now, "key": key, "max_failures": max_failures},
    )


def forget(connection: Connection, keys: Sequence[str]) -> None:
    """Clear `keys` (a successful sign-in clears its own username's count)."""
    connection.execute(_FORGET, {"keys": list(keys)})


def prune(connection: Connection, window_s: float, now: float | None = None) -> None:
    """Drop rows that neither lock anything nor count in a window any more."""
    now = time.time() if now is None else now
    connection.execute(_PRUNE, {"now": now, "start": now - window_s})
