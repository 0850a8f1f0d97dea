"""The cost ledger: append-only charges, and every total derived from them.

There is deliberately no update or delete here; the migration adds triggers that refuse them.
A charge carries an idempotency key, unique in the table, so a retried charge is never doubled.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime

from sqlalchemy import Connection, func, select
from sqlalchemy.orm import Session

from backend.db.base import UTCDateTime, utcnow
from backend.db.models import CostEntry, Person
from backend.db.runs import get_run
from backend.db.session import statement


def charge(
    session: Session,
    *,
    run_id: int,
    tier: str,
    labels: int,
    demos: int,
    amount: float,
    reason: str,
    idempotency_key: str,
    person_id: int | None = None,
    rollout_id: int | None = None,
    assignment_id: str | None = None,
    known_new: bool = False,
) -> tuple[CostEntry, bool]:
    """Append a charge, or return the one already made under `idempotency_key`.

    Returns (entry, created). Callers hold the write transaction (and, on PostgreSQL, a row lock
    on what is being charged), so the lookup-then-insert cannot race; the unique key backs it up.
    known_new=True skips the lookup when the caller's own locked state already proves that no
    charge exists (a duplicate would still be refused by the unique key).
    """
    if not known_new:
        existing = session.scalars(
            select(CostEntry).where(CostEntry.idempotency_key == idempotency_key)
        ).first()
        if existing is not None:
            return existing, False
    if amount < 0 or labels < 0 or demos < 0:
        raise ValueError("a charge's amount, labels and demos are never negative")
    entry = CostEntry(
        run_id=run_id,
        tier=tier,
        labels=labels,
        demos=demos,
        amount=amount,
        reason=reason[:200],
        idempotency_key=idempotency_key,
        person_id=person_id,
        rollout_id=rollout_id,
        assignment_id=assignment_id,
    )
    session.add(entry)
    session.flush()
    return entry, True


_APPEND_CHARGE = statement(
    "INSERT INTO cost_ledger (run_id, tier, person_id, rollout_id, assignment_id, labels,"
    " demos, amount, reason, idempotency_key, created_at) VALUES (:run_id, :tier, :person_id,"
    " :rollout_id, :assignment_id, :labels, :demos, :amount, :reason, :idempotency_key,"
    " :created_at) RETURNING id",
    created_at=UTCDateTime(),
)


def append_charge(
    connection: Connection,
    *,
    run_id: int,
    tier: str,
    labels: int,
    demos: int,
    amount: float,
    reason: str,
    idempotency_key: str,
    person_id: int | None = None,
    rollout_id: int | None = None,
    assignment_id: str | None = None,
    now: datetime | None = None,
) -> int:
    """Append a charge the caller knows to be new (its own locked state proves no charge under
    `idempotency_key` exists; the unique key refuses a duplicate all the same); returns its id.

    The Core twin of `charge(..., known_new=True)` for the label submission hot path.
    """
    if amount < 0 or labels < 0 or demos < 0:
        raise ValueError("a charge's amount, labels and demos are never negative")
    values = {
        "run_id": run_id,
        "tier": tier,
        "person_id": person_id,
        "rollout_id": rollout_id,
        "assignment_id": assignment_id,
        "labels": labels,
        "demos": demos,
        "amount": amount,
        "reason": reason[:200],
        "idempotency_key": idempotency_key,
        "created_at": now or utcnow(),
    }
    return connection.execute(_APPEND_CHARGE, values).scalar_one()


@dataclass
class TierCost:
    labels: int = 0
    demos: int = 0
    cost: float = 0.0


@dataclass
class RunCosts:
    total: float = 0.0
    by_tier: dict[str, TierCost] = field(default_factory=dict)


def costs_for_run(session: Session, run_id: int) -> RunCosts:
    """Totals per tier of the run's hierarchy (zeros for tiers not yet charged), from the ledger."""
    run = get_run(session, run_id)
    costs = RunCosts(by_tier={t["tier"]: TierCost() for t in run.tiers})
    rows = session.execute(
        select(
            CostEntry.tier,
            func.sum(CostEntry.labels),
            func.sum(CostEntry.demos),
            func.sum(CostEntry.amount),
        )
        .where(CostEntry.run_id == run_id)
        .group_by(CostEntry.tier)
    )
    for tier, labels, demos, amount in rows:
        costs.by_tier[tier] = TierCost(int(labels or 0), int(demos or 0), float(amount or 0.0))
    costs.total = sum(c.cost for c in costs.by_tier.values())
    return costs


def total_cost(session: Session, run_id: int) -> float:
    return float(
        session.scalar(
            select(func.coalesce(func.sum(CostEntry.amount), 0.0)).where(CostEntry.run_id == run_id)
        )
    )


@dataclass
class PersonCost:
    username: str
    role: str
    tier: str
    labels: int
    demos: int
    cost: float


def costs_by_person(session: Session, run_id: int | None = None) -> list[PersonCost]:
    """What each person labelled and earned (all runs, or one), for the admin dashboards."""
    query = (
        select(
            Person.username,
            Person.role,
            CostEntry.tier,
            func.sum(CostEntry.labels),
            func.sum(CostEntry.demos),
            func.sum(CostEntry.amount),
        )
        .join(Person, Person.id == CostEntry.person_id)
        .group_by(Person.username, Person.role, CostEntry.tier)
        .order_by(Person.username, CostEntry.tier)
    )
    if run_id is not None:
        query = query.where(CostEntry.run_id == run_id)
    return [
        PersonCost(u, r, t, int(n or 0), int(d or 0), float(a or 0.0))
        for u, r, t, n, d, a in session.execute(query)
    ]
