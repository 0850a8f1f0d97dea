"""Labelling: leasing roll-outs to people, their submissions, and programmatic tiers' labels.

Leases. A person asking for work leases the oldest open LabelTask of their tier whose lease is
free or expired; the lease is written on the task row in the same transaction. On PostgreSQL the
task row is selected `FOR UPDATE SKIP LOCKED`, so concurrent claims skip each other's rows and a
row claimed and committed meanwhile is re-checked and skipped; on SQLite the claim runs in a
`BEGIN IMMEDIATE` write transaction (Database.session()), which serialises claims. A partial unique
index (one active assignment per task) backs both. An expired lease is simply claimable again: the
old assignment is marked expired when the task is handed to the next person.

One open assignment per person and tier (API.md v1.1): `take_assignment` gives back the
person's own open assignment before it claims a new one (serialised per person: SQLite's write
lock, a PostgreSQL advisory lock), so a second device or a retried request resumes the same
roll-out instead of stranding one. `release_assignment` hands a roll-out back at once: its lease
and its budget reservation end, nothing is charged.

Submissions are all-or-nothing (one transaction: labels, the ledger charge, the assignment's and
the task's new state) and idempotent: the body's digest is kept, the same body again returns the
first answer, a different one is a Conflict.
"""

from __future__ import annotations

import functools
import hashlib
import json
import re
import uuid
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta

import numpy as np
import orjson
from sqlalchemy import JSON, Connection, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.db import frame_routes
from backend.db.base import UTCDateTime, utcnow
from backend.db.errors import Conflict, InvalidInput, NotFound
from backend.db.frame_routes import SENT_TO_TIER
from backend.db.ledger import append_charge, charge
from backend.db.models import (
    Assignment,
    AssignmentStatus,
    CostEntry,
    Frame,
    Run,
    RunStatus,
)
from backend.db.rollouts import get_rollout
from backend.db.runs import get_run
from backend.db.schemas import check_control
from backend.db.session import connection_of, statement
from backend.db.unsure import record_unsure
from backend.sim.limits import STEP_BOUNDS
from backend.supervisors.tiers import PROGRAMMATIC_TIERS, cost_per_label

# Runs in these states hand out no work.
_IDLE_RUN_STATUSES = (RunStatus.done, RunStatus.failed, RunStatus.paused, RunStatus.cancelled)


def _is_postgres(session: Session) -> bool:
    return session.get_bind().dialect.name == "postgresql"


# What a run has spent (its ledger) plus what its open assignments hold in reserve at :now
# (a lapsed lease reserves nothing).
_COMMITTED_SQL = (
    "(SELECT COALESCE(SUM(l.amount), 0) FROM cost_ledger l WHERE l.run_id = {run})"
    " + (SELECT COALESCE(SUM(a.reserved), 0) FROM assignments a WHERE a.run_id = {run}"
    " AND a.status = 'active' AND a.expires_at > :now)"
)


@functools.cache
def _claim_statement(postgres: bool, by_run: bool, skipping: bool):
    idle = ", ".join(f"'{s}'" for s in _IDLE_RUN_STATUSES)
    sql = (
        "SELECT t.id, t.run_id, t.rollout_id, t.lease_expires_at IS NOT NULL, r.budget"
        " FROM label_tasks t JOIN runs r ON r.id = t.run_id"
        " WHERE t.tier = :tier AND t.status = 'open'"
        " AND (t.lease_expires_at IS NULL OR t.lease_expires_at <= :now)"
        f" AND r.status NOT IN ({idle})"
        # A spent budget hands out nothing (the exact cost of one roll-out is checked after).
        f" AND (r.budget IS NULL OR r.budget > {_COMMITTED_SQL.format(run='r.id')})"
        + (" AND t.run_id = :run_id" if by_run else "")
        + (" AND t.run_id NOT IN :skipped" if skipping else "")
        + " ORDER BY t.id LIMIT 1"
        + (" FOR UPDATE OF t SKIP LOCKED" if postgres else "")
    )
    return statement(
        sql,
        columns="id run_id rollout_id leased_before budget",
        expanding="skipped" if skipping else "",
        now=UTCDateTime(),
    )


_RUN_TIERS = statement(
    "SELECT tiers, options FROM runs WHERE id = :id",
    columns="tiers options",
    types={"tiers": JSON, "options": JSON},
)
_FRAME_COUNT = statement(
    "SELECT count(*) FROM frames f LEFT JOIN frame_routes r ON r.frame_id = f.id"
    f" WHERE f.rollout_id = :rollout_id AND {SENT_TO_TIER}",
    columns="count",
)
_COMMITTED = statement(
    "SELECT " + _COMMITTED_SQL.format(run=":run_id"), columns="committed", now=UTCDateTime()
)
_ADVISORY_LOCK = statement("SELECT pg_advisory_xact_lock(:kind, :key)")
_EXPIRE_TASK_LEASES = statement(
    "UPDATE assignments SET status = 'expired' WHERE task_id = :task_id AND status = 'active'"
)
_INSERT_ASSIGNMENT = statement(
    "INSERT INTO assignments (id, task_id, run_id, rollout_id, tier, person_id, status,"
    " created_at, expires_at, reserved) VALUES (:id, :task_id, :run_id, :rollout_id, :tier,"
    " :person_id, 'active', :created_at, :expires_at, :reserved)",
    created_at=UTCDateTime(),
    expires_at=UTCDateTime(),
)
_LEASE_TASK = statement(
    "UPDATE label_tasks SET lease_expires_at = :expires_at WHERE id = :id",
    expires_at=UTCDateTime(),
)
# pg_advisory_xact_lock's first key: this lock class (the second is the run id).
_BUDGET_LOCK_CLASS = 0x1ADD


def _assignment_cost(connection: Connection, run_id: int, rollout_id: int, tier: str) -> float:
    """What submitting this roll-out will be charged: one label per frame sent to the tier, at
    the run's rate."""
    tiers, options = connection.execute(_RUN_TIERS, {"id": run_id}).one()
    frames = connection.execute(_FRAME_COUNT, {"rollout_id": rollout_id, "tier": tier})
    return tier_cost_per_label(tiers, tier, options) * int(frames.scalar_one())


def _advisory_lock(connection: Connection, kind: int, key: int) -> None:
    """A PostgreSQL lock of (kind, key) held until the transaction ends."""
    connection.execute(_ADVISORY_LOCK, {"kind": kind, "key": key})


def _budget_covers(
    connection: Connection, run_id: int, budget: float, cost: float, now: datetime
) -> bool:
    """Whether what is left of the run's budget covers `cost`. On PostgreSQL claims of one
    run are serialised first (a transaction-scoped advisory lock), so two claims never both
    spend the same remainder; SQLite's write lock already serialises them."""
    if connection.dialect.name == "postgresql":
        _advisory_lock(connection, _BUDGET_LOCK_CLASS, run_id)
    committed = connection.execute(_COMMITTED, {"run_id": run_id, "now": now}).scalar_one()
    return float(committed) + cost <= budget + 1e-9


def claim_assignment(
    session: Session | Connection,
    person_id: int,
    tier: str,
    lease_seconds: float,
    *,
    run_id: int | None = None,
    now: datetime | None = None,
) -> Assignment | None:
    """Lease the next roll-out waiting for `tier` to a person, or None when there is no work.

    Call inside a write unit of work (Database.session() or .connection()); the lease is taken
    when it commits. The rows are written with Core statements (the hot path of handing out
    work): the Assignment returned carries the new row's values but is not attached to the
    session.
    """
    now = now or utcnow()
    connection = connection_of(session)
    postgres = connection.dialect.name == "postgresql"
    # Runs whose budget cannot cover their next roll-out are skipped, and the next run's work
    # is looked at: a few runs at most in practice.
    skipped: list[int] = []
    while True:
        params = {"tier": tier, "now": now, "run_id": run_id, "skipped": skipped}
        claim = _claim_statement(postgres, run_id is not None, bool(skipped))
        row = connection.execute(claim, params).fetchone()
        if row is None:
            return None
        task_id, task_run_id, rollout_id, leased_before, budget = row
        reserved = None
        if budget is None:
            break
        reserved = _assignment_cost(connection, task_run_id, rollout_id, tier)
        if _budget_covers(connection, task_run_id, float(budget), reserved, now):
            break
        skipped.append(task_run_id)
    if leased_before:  # leased before and the lease ran out
        connection.execute(_EXPIRE_TASK_LEASES, {"task_id": task_id})
    expires_at = now + timedelta(seconds=lease_seconds)
    assignment = Assignment(
        id=str(uuid.uuid4()),
        task_id=task_id,
        run_id=task_run_id,
        rollout_id=rollout_id,
        tier=tier,
        person_id=person_id,
        status=AssignmentStatus.active,
        created_at=now,
        expires_at=expires_at,
    )
    connection.execute(
        _INSERT_ASSIGNMENT,
        {
            "id": assignment.id,
            "task_id": task_id,
            "run_id": task_run_id,
            "rollout_id": rollout_id,
            "tier": tier,
            "person_id": person_id,
            "created_at": now,
            "expires_at": expires_at,
            "reserved": reserved,
        },
    )
    connection.execute(_LEASE_TASK, {"expires_at": expires_at, "id": task_id})
    return assignment


# pg_advisory_xact_lock's first key for one person's claims (the second is the person's id).
_PERSON_LOCK_CLASS = 0x1ADE


_ASSIGNMENT_COLUMNS = " ".join(Assignment.__table__.columns.keys())
_ASSIGNMENT_TIMES = {name: UTCDateTime() for name in ("created_at", "expires_at", "submitted_at")}
# [by tier]: a select() built per call cost 0.6 ms more than this (and the claim's others).
_OPEN_ASSIGNMENT = {
    by_tier: statement(
        f"SELECT {_ASSIGNMENT_COLUMNS.replace(' ', ', ')} FROM assignments"
        " WHERE person_id = :person_id AND status = 'active'"
        " AND expires_at > :now"
        + (" AND tier = :tier" if by_tier else "")
        + " ORDER BY created_at LIMIT 1",
        columns=_ASSIGNMENT_COLUMNS,
        types=_ASSIGNMENT_TIMES,
        now=UTCDateTime(),
    )
    for by_tier in (False, True)
}


def open_assignment(
    session: Session | Connection,
    person_id: int,
    tier: str | None = None,
    *,
    now: datetime | None = None,
) -> Assignment | None:
    """The person's own open assignment (active, lease not run out) for `tier` (any tier when
    None), the oldest first; None if they hold none. Not attached to any session."""
    params = {"person_id": person_id, "now": now or utcnow(), "tier": tier}
    row = connection_of(session).execute(_OPEN_ASSIGNMENT[tier is not None], params)
    row = row.mappings().first()
    return Assignment(**row) if row is not None else None


def take_assignment(
    session: Session | Connection,
    person_id: int,
    tier: str,
    lease_seconds: float,
    *,
    run_id: int | None = None,
    now: datetime | None = None,
) -> tuple[Assignment, bool] | None:
    """(assignment, resumed): the person's own open assignment for `tier` if they hold one
    (resumed True), else a newly claimed one (claim_assignment; resumed False); None when there
    is no work. Conflict if they hold one of another run than `run_id` (one open assignment per
    person and tier). Call inside a write unit of work."""
    now = now or utcnow()
    connection = connection_of(session)
    if connection.dialect.name == "postgresql":
        # Two requests of one person at once (two devices) must not both find none and claim.
        _advisory_lock(connection, _PERSON_LOCK_CLASS, person_id)
    held = open_assignment(connection, person_id, tier, now=now)
    if held is not None:
        if run_id is not None and held.run_id != run_id:
            raise Conflict(
                f"you hold assignment {held.id} (roll-out {held.rollout_id} of run "
                f"{held.run_id}) for the {tier} tier; submit or release it first"
            )
        return held, True
    claimed = claim_assignment(connection, person_id, tier, lease_seconds, run_id=run_id, now=now)
    return (claimed, False) if claimed is not None else None


_LOCK_TASK_OF = statement(
    "SELECT id FROM label_tasks"
    " WHERE id = (SELECT task_id FROM assignments WHERE id = :id) FOR UPDATE"
)


def _lock_task_of(connection: Connection, assignment_id: str) -> bool:
    """On PostgreSQL, lock the assignment's task row first, the order claims use, so a release
    or submission never deadlocks with a claim; the caller then locks the assignment (True).
    SQLite's write transaction already holds the database's write lock (False)."""
    if connection.dialect.name != "postgresql":
        return False
    connection.execute(_LOCK_TASK_OF, {"id": assignment_id})
    return True


_RELEASE_ROW = {  # [locked]
    lock: statement(
        "SELECT person_id, status, expires_at <= :now, task_id, tier FROM assignments"
        " WHERE id = :id" + (" FOR UPDATE" if lock else ""),
        columns="person_id status lapsed task_id tier",
        now=UTCDateTime(),
    )
    for lock in (False, True)
}
_EXPIRE_NOW = statement(
    "UPDATE assignments SET status = 'expired', expires_at = :now WHERE id = :id",
    now=UTCDateTime(),
)
_UNLEASE_TASK = statement(
    "UPDATE label_tasks SET lease_expires_at = NULL WHERE id = :id AND status = 'open'"
)


def release_assignment(
    session: Session | Connection,
    assignment_id: str,
    person_id: int,
    *,
    now: datetime | None = None,
) -> str | None:
    """Give an assignment back: its roll-out is claimable again at once and its budget
    reservation ends (a released assignment is marked expired, its lease ended now); nothing is
    charged. Its tier if it was released, None if it had already lapsed or been released
    (nothing to do). NotFound for an unknown id; Conflict if it is someone else's or
    submitted."""
    now = now or utcnow()
    check_assignment_id(assignment_id)
    connection = connection_of(session)
    lock = _lock_task_of(connection, assignment_id)
    row = connection.execute(_RELEASE_ROW[lock], {"now": now, "id": assignment_id}).fetchone()
    if row is None:
        raise NotFound(f"no assignment {assignment_id}")
    owner, status, lapsed, task_id, tier = row
    if owner != person_id:
        raise Conflict(f"assignment {assignment_id} belongs to someone else")
    if status == AssignmentStatus.submitted:
        raise Conflict(f"assignment {assignment_id} is already submitted; nothing to release")
    if status != AssignmentStatus.active or lapsed:
        return None  # already back in the queue (perhaps handed to someone else since)
    connection.execute(_EXPIRE_NOW, {"now": now, "id": assignment_id})
    connection.execute(_UNLEASE_TASK, {"id": task_id})
    if isinstance(session, Session):  # an Assignment it loaded before is stale now
        loaded = session.identity_map.get(session.identity_key(Assignment, assignment_id))
        if loaded is not None:
            session.expire(loaded)
    return tier


_UUID = re.compile(r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}")


def check_assignment_id(assignment_id: object) -> None:
    """NotFound unless `assignment_id` is a uuid: anything else cannot name an assignment, and
    no query sees it (PostgreSQL refuses a NUL byte in text with an error, not an empty answer)."""
    if not isinstance(assignment_id, str) or not _UUID.fullmatch(assignment_id):
        raise NotFound(f"no assignment {str(assignment_id)[:64]!r}")


def get_assignment(session: Session, assignment_id: str, *, lock: bool = False) -> Assignment:
    """The assignment (re-read, and row-locked on PostgreSQL, with lock=True); NotFound if none.

    Anything that is not a uuid cannot name one and is NotFound without a query (so no string,
    however odd, reaches the database).
    """
    check_assignment_id(assignment_id)
    query = select(Assignment).where(Assignment.id == assignment_id)
    if lock:
        query = query.execution_options(populate_existing=True)
        if _is_postgres(session):
            query = query.with_for_update()
    assignment = session.scalars(query).first()
    if assignment is None:
        raise NotFound(f"no assignment {assignment_id}")
    return assignment


def expire_leases(session: Session, now: datetime | None = None) -> int:
    """Mark active assignments past their lease as expired; returns how many.

    Not needed for correctness (claims ignore expired leases anyway), but keeps the table honest
    for dashboards; the worker may call it periodically.
    """
    now = now or utcnow()
    result = session.execute(
        update(Assignment)
        .where(Assignment.status == AssignmentStatus.active, Assignment.expires_at <= now)
        .values(status=AssignmentStatus.expired)
    )
    return int(result.rowcount or 0)


@dataclass(frozen=True)
class Submission:
    assignment_id: str
    labels: int
    cost: float
    created: bool  # False: the same body was submitted before; nothing new was stored or charged


def submission_digest(
    checked: Sequence[tuple[int, list[float]]], unsure: Collection[int] = ()
) -> str:
    """A digest of a submission's content (its labels as _checked_labels gives them, and the
    "can't tell" flags), independent of the order of its labels: a repeated submission is the
    same body if and only if it matches."""
    digest = hashlib.sha256(json.dumps(sorted(checked)).encode()).hexdigest()
    if unsure:  # part of what was submitted: the same labels with other flags are another body
        digest = hashlib.sha256(f"{digest} unsure {sorted(unsure)}".encode()).hexdigest()
    return digest


def run_cost_per_label(run: Run, tier: str) -> float:
    """One label's cost for this run: the run's cost_per_demo for the tier, else the default
    (a tier the run routes states to, beneath its own, is priced at its default)."""
    return tier_cost_per_label(run.tiers, tier, run.options)


def tier_cost_per_label(tiers: list[dict], tier: str, options: dict | None = None) -> float:
    """The same from a run's `tiers` and `options` columns (the hot path reads only those)."""
    for entry in tiers:
        if entry["tier"] == tier:
            return cost_per_label(tier, entry.get("cost_per_demo"))
    if tier in (options or {}).get("routes", ()):
        return cost_per_label(tier)
    raise ValueError(f"tier {str(tier)!r} is not in this run's hierarchy")


@functools.cache
def _insert_labels_statement(postgres: bool):
    # One statement whatever the number of labels: the (frame id, control) pairs travel as one
    # JSON array that the database unpacks, the rest of each row is the same for every label.
    # An executemany (Core insert() or text()) spends 5-10 us of SQLAlchemy per row.
    if postgres:
        pairs = "json_array_elements(CAST(:pairs AS JSON)) AS j"
        frame, control = "CAST(j.value ->> 0 AS INTEGER)", "j.value -> 1"
    else:
        pairs = "json_each(:pairs) AS j"
        frame, control = "json_extract(j.value, '$[0]')", "json_extract(j.value, '$[1]')"
    return statement(
        "INSERT INTO labels (frame_id, rollout_id, run_id, tier, person_id, assignment_id,"
        f" ledger_entry_id, control, cost, created_at) SELECT {frame},"
        " CAST(:rollout_id AS INTEGER), CAST(:run_id AS INTEGER), CAST(:tier AS VARCHAR),"
        " CAST(:person_id AS INTEGER), CAST(:assignment_id AS VARCHAR),"
        f" CAST(:ledger_entry_id AS INTEGER), {control}, CAST(:cost AS FLOAT), :created_at"
        f" FROM {pairs}",
        created_at=UTCDateTime(),
    )


def insert_labels(
    session: Session | Connection,
    pairs: Sequence[tuple[int, Sequence[float]]],
    *,
    rollout_id: int,
    run_id: int,
    tier: str,
    ledger_entry_id: int,
    cost: float,
    created_at: datetime,
    person_id: int | None = None,
    assignment_id: str | None = None,
) -> None:
    """One label row per (frame id, control) pair, the other columns alike, in one statement.
    Controls are checked before this (finite floats: orjson would write NaN as null)."""
    if not pairs:
        return
    connection = connection_of(session)
    connection.execute(
        _insert_labels_statement(connection.dialect.name == "postgresql"),
        {
            "pairs": orjson.dumps(pairs).decode(),
            "rollout_id": rollout_id,
            "run_id": run_id,
            "tier": tier,
            "person_id": person_id,
            "assignment_id": assignment_id,
            "ledger_entry_id": ledger_entry_id,
            "cost": cost,
            "created_at": created_at,
        },
    )


_SUBMISSION_SQL = (
    "SELECT a.person_id, a.status, a.submission_hash, a.labels_count, a.cost,"
    " a.expires_at <= :now AS lapsed, a.expires_at, a.task_id, a.run_id, a.rollout_id, a.tier,"
    " r.tiers, r.options FROM assignments a JOIN runs r ON r.id = a.run_id WHERE a.id = :id"
)
_SUBMISSION_ROW = {
    lock: statement(
        _SUBMISSION_SQL + (" FOR UPDATE OF a" if lock else ""),
        columns="person_id status submission_hash labels_count cost lapsed expires_at task_id"
        " run_id rollout_id tier tiers options",
        types={"expires_at": UTCDateTime(), "tiers": JSON, "options": JSON},
        now=UTCDateTime(),
    )
    for lock in (False, True)
}
# The frames the assignment's tier labels: the roll-out's, less those routed elsewhere.
_ROLLOUT_FRAME_IDS = statement(
    "SELECT f.id FROM frames f LEFT JOIN frame_routes r ON r.frame_id = f.id"
    f" WHERE f.rollout_id = :rollout_id AND {SENT_TO_TIER}",
    columns="id",
)
_MARK_SUBMITTED = statement(
    "UPDATE assignments SET status = 'submitted', submitted_at = :now, submission_hash = :digest,"
    " labels_count = :labels, cost = :cost WHERE id = :id",
    now=UTCDateTime(),
)
_MARK_TASK_DONE = statement(
    "UPDATE label_tasks SET status = 'done', done_at = :now, lease_expires_at = NULL"
    " WHERE id = :id",
    now=UTCDateTime(),
)
_MARK_ROLLOUT_LABELLED = statement("UPDATE rollouts SET status = 'labelled' WHERE id = :id")
# A roll-out routed per state is labelled once every tier sent frames of it has answered.
_MARK_WHOLE_ROLLOUT_LABELLED = statement(
    "UPDATE rollouts SET status = 'labelled' WHERE id = :id"
    " AND NOT EXISTS (SELECT 1 FROM frame_routes WHERE rollout_id = :id)"
)


def _mark_labelled_if_answered(
    connection: Connection, rollout_id: int, tier: str, tiers: list[dict], options: dict | None
) -> None:
    """Once `tier` has answered: the roll-out is labelled, or, routed per state, once every
    tier sent frames of it has answered (a programmatic tier or a person, in either order)."""
    if connection.execute(_MARK_WHOLE_ROLLOUT_LABELLED, {"id": rollout_id}).rowcount:
        return
    chain = frame_routes.chain_of((options or {}).get("routes", ()), tiers[0]["tier"], tier)
    if frame_routes.labelling_complete(connection, rollout_id, chain):
        connection.execute(_MARK_ROLLOUT_LABELLED, {"id": rollout_id})


def submit_labels(
    session: Session | Connection,
    assignment_id: str,
    person_id: int,
    labels: Sequence[tuple[int, Sequence[float]]],
    *,
    unsure: Collection[int] = (),
    now: datetime | None = None,
) -> Submission:
    """Store one label per frame of the assignment and charge them, all in one transaction.

    labels: (frame_id, control) pairs. `unsure`: frame ids the person could not tell; they are
    among `labels` like every frame (and checked alike), but are recorded in unsure_frames
    instead of being stored or charged as labels (backend/db/unsure.py).

    NotFound for an unknown assignment; Conflict if it is someone else's, expired, or already
    submitted with different labels; InvalidInput (a ValueError) if a control is out of bounds
    or the frames are not exactly the roll-out's.

    The hot path of labelling: nine Core statements and no ORM.
    """
    now = now or utcnow()
    check_assignment_id(assignment_id)
    connection = connection_of(session)
    lock = _lock_task_of(connection, assignment_id)
    row = connection.execute(_SUBMISSION_ROW[lock], {"now": now, "id": assignment_id}).fetchone()
    if row is None:
        raise NotFound(f"no assignment {assignment_id}")
    owner, status, digest_before, count_before, cost_before, lapsed, expires_at = row[:7]
    task_id, run_id, rollout_id, tier, tiers, options = row[7:]
    if owner != person_id:
        raise Conflict(f"assignment {assignment_id} belongs to someone else")
    checked = _checked_labels(labels)
    unsure = {int(f) for f in unsure}
    digest = submission_digest(checked, unsure)
    if status == AssignmentStatus.submitted:
        if digest_before == digest:
            return Submission(assignment_id, count_before or 0, cost_before or 0.0, False)
        raise Conflict(f"assignment {assignment_id} was already submitted with different labels")
    if status == AssignmentStatus.expired or lapsed:
        raise Conflict(f"assignment {assignment_id} expired at {expires_at.isoformat()}")

    frame_ids = set(
        connection.execute(_ROLLOUT_FRAME_IDS, {"rollout_id": rollout_id, "tier": tier}).scalars()
    )
    _check_frames_match(frame_ids, [f for f, _ in checked])
    unsure &= frame_ids
    if unsure:
        checked = [(f, c) for f, c in checked if f not in unsure]

    per_label = tier_cost_per_label(tiers, tier, options)
    amount = per_label * len(checked)
    # The assignment is active and locked: no charge for it can exist yet (and the unique
    # idempotency key would refuse a second one).
    entry_id = append_charge(
        connection,
        run_id=run_id,
        tier=tier,
        labels=len(checked),
        demos=1,
        amount=amount,
        reason=f"{len(checked)} {tier} labels of roll-out {rollout_id}"
        + (f" ({len(unsure)} frames: can't tell, not charged)" if unsure else ""),
        idempotency_key=f"assignment:{assignment_id}",
        person_id=person_id,
        rollout_id=rollout_id,
        assignment_id=assignment_id,
        now=now,
    )
    insert_labels(
        connection,
        checked,
        rollout_id=rollout_id,
        run_id=run_id,
        tier=tier,
        ledger_entry_id=entry_id,
        cost=per_label,
        created_at=now,
        person_id=person_id,
        assignment_id=assignment_id,
    )
    record_unsure(connection, assignment_id, person_id, unsure, now)
    connection.execute(
        _MARK_SUBMITTED,
        {"now": now, "digest": digest, "labels": len(checked), "cost": amount, "id": assignment_id},
    )
    connection.execute(_MARK_TASK_DONE, {"now": now, "id": task_id})
    _mark_labelled_if_answered(connection, rollout_id, tier, tiers, options)
    if isinstance(session, Session):  # an Assignment it loaded before is stale now
        loaded = session.identity_map.get(session.identity_key(Assignment, assignment_id))
        if loaded is not None:
            session.expire(loaded)
    return Submission(assignment_id, len(checked), amount, True)


_BOUND_ARRAY = np.asarray(STEP_BOUNDS, dtype=np.float64)


def _checked_labels(
    labels: Sequence[tuple[int, Sequence[float]]],
) -> list[tuple[int, list[float]]]:
    """(frame id, control as 4 floats) for each label; InvalidInput naming every offending
    component (loc labels.i.control) otherwise.

    One vectorised bounds check for the usual body (plain numbers, 4 per control, all within
    bounds: a NaN fails `<=` too); anything else goes label by label through check_control,
    which words the errors.
    """
    controls = [c for _, c in labels]
    kinds = {x.__class__ for c in controls for x in c} if controls else set()
    if kinds <= {float, int} and all(c.__class__ in (list, tuple) for c in controls):
        try:
            array = np.array(controls, dtype=np.float64)
        except (ValueError, TypeError):  # ragged: some control has the wrong length
            array = None
        if (
            array is not None
            and array.shape == (len(controls), len(_BOUND_ARRAY))
            and bool((np.abs(array) <= _BOUND_ARRAY).all())
        ):
            frame_ids = [int(f) for f, _ in labels]
            # + 0.0 turns -0.0 into 0.0: JavaScript sends -0 as 0, and a retried body must
            # digest the same whichever client wrote it.
            return list(zip(frame_ids, (array + 0.0).tolist(), strict=True))
    checked: list[tuple[int, list[float]]] = []
    errors: list[dict] = []
    for i, (frame_id, control) in enumerate(labels):
        try:
            checked.append((int(frame_id), [x + 0.0 for x in check_control(control)]))
        except ValueError as exc:
            errors.append({"loc": ["labels", i, "control"], "msg": str(exc)})
    if errors:
        raise InvalidInput(errors)
    return checked


def _check_frames_match(expected: set[int], given: list[int]) -> None:
    errors: list[dict] = []
    seen: set[int] = set()
    for i, frame_id in enumerate(given):
        if frame_id in seen:
            errors.append(
                {"loc": ["labels", i, "frame_id"], "msg": f"frame {frame_id} is labelled twice"}
            )
        elif frame_id not in expected:
            errors.append(
                {
                    "loc": ["labels", i, "frame_id"],
                    "msg": f"frame {frame_id} is not one of this assignment's frames",
                }
            )
        seen.add(frame_id)
    missing = sorted(expected - seen)
    if missing:
        shown = ", ".join(map(str, missing[:10])) + (" ..." if len(missing) > 10 else "")
        errors.append(
            {
                "loc": ["labels"],
                "msg": f"one label per frame is needed; {len(missing)} missing: {shown}",
            }
        )
    if errors:
        raise InvalidInput(errors)


def record_programmatic_labels(
    session: Session,
    run_id: int,
    rollout_id: int,
    tier: str,
    controls: Sequence[Sequence[float]],
    idempotency_key: str,
) -> CostEntry:
    """A programmatic tier's labels for a whole roll-out (one control per frame, in t order),
    charged once: calling again with the same idempotency_key stores and charges nothing and
    returns the first charge.

    Only the frames sent to the tier are stored and charged (all of them, unless the roll-out
    was routed per state: frame_routes), as a person's submission labels only those.
    """
    if tier not in PROGRAMMATIC_TIERS:
        raise ValueError(
            f"{str(tier)!r} is not a programmatic tier ({', '.join(PROGRAMMATIC_TIERS)})"
        )
    existing = session.scalars(
        select(CostEntry).where(CostEntry.idempotency_key == idempotency_key)
    ).first()
    if existing is not None:
        return existing
    run = get_run(session, run_id)
    rollout = get_rollout(session, rollout_id)
    if rollout.run_id != run.id:
        raise ValueError(f"roll-out {rollout_id} belongs to run {rollout.run_id}, not {run_id}")
    per_label = run_cost_per_label(run, tier)
    frames = session.execute(
        select(Frame.id, Frame.t).where(Frame.rollout_id == rollout_id).order_by(Frame.t)
    ).all()
    if len(controls) != len(frames):
        raise ValueError(
            f"roll-out {rollout_id} has {len(frames)} frames, got {len(controls)} controls"
        )
    checked = []
    for t, control in enumerate(controls):
        try:
            checked.append(check_control(control))
        except ValueError as exc:
            raise ValueError(f"control for frame t={t}: {exc}") from None
    sent = frame_routes.steps_for(session, rollout_id, tier)
    bought = [
        (frame_id, control)
        for (frame_id, t), control in zip(frames, checked, strict=True)
        if t in sent
    ]
    routed_only = tier in (run.options or {}).get("routes", ())
    if not routed_only:  # a tier routed to has no demonstrations of its own to cap
        cap = int(run.tier_settings(tier)["demos"])
        demos_so_far = session.scalar(
            select(func.coalesce(func.sum(CostEntry.demos), 0)).where(
                CostEntry.run_id == run.id, CostEntry.tier == tier
            )
        )
        if demos_so_far >= cap:
            raise Conflict(f"run {run.id} has used its cap of {cap} {tier} demonstrations")
    now = utcnow()
    try:
        with session.begin_nested():
            entry, _ = charge(
                session,
                run_id=run.id,
                tier=tier,
                labels=len(bought),
                # A per-state run's roll-outs are demonstrations of its own tier, whoever
                # labels some of their frames.
                demos=0 if routed_only else 1,
                amount=per_label * len(bought),
                reason=f"{len(bought)} {tier} labels of roll-out {rollout_id}",
                idempotency_key=idempotency_key,
                rollout_id=rollout_id,
            )
            insert_labels(
                session,
                bought,
                rollout_id=rollout_id,
                run_id=run.id,
                tier=tier,
                ledger_entry_id=entry.id,
                cost=per_label,
                created_at=now,
            )
            _mark_labelled_if_answered(
                connection_of(session), rollout_id, tier, run.tiers, run.options
            )
        session.expire(rollout, ["status"])  # written by a Core statement
    except IntegrityError:
        # Another process charged the same key between our lookup and insert: theirs stands.
        existing = session.scalars(
            select(CostEntry).where(CostEntry.idempotency_key == idempotency_key)
        ).first()
        if existing is None:
            raise
        return existing
    return entry
