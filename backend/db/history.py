"""A person's own record: the roll-outs they submitted, what they were paid, and how far they
are through the tutorial. Reads only; every figure is derived from the assignments, the cost
ledger (the source of truth for money) and the known-answer responses. A submitted roll-out is
a pydantic dataclass, so the API returns it as it is."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Annotated

from pydantic import Field
from pydantic.dataclasses import dataclass as pydantic_dataclass
from sqlalchemy import Connection, func, select
from sqlalchemy.orm import Session

from backend.db.models import Assignment, AssignmentStatus, CostEntry, Run, UnsureFrame
from backend.db.session import connection_of, statement
from backend.db.unsure import unsure_counts


@pydantic_dataclass(frozen=True)
class SubmittedRollout:
    """One submitted roll-out of a person's, as GET /api/v1/me/submissions lists it."""

    assignment_id: str
    run_id: int
    run_name: str
    rollout_id: int
    tier: str
    submitted_at: datetime
    labels: Annotated[int, Field(description="labels stored and charged")]
    unsure: Annotated[
        int, Field(description='frames marked "I can\'t tell": not stored, not charged')
    ]
    cost: Annotated[
        float, Field(description="what this roll-out's labels were charged, in cost units")
    ]


@dataclass(frozen=True)
class Record:
    submissions: list[SubmittedRollout]  # newest first, at most `limit`
    rollouts: int  # all submitted, not only those listed
    labels: int
    unsure: int
    earned: float  # the ledger's charges for this person's work


def record_of(session: Session, person_id: int, limit: int = 100) -> Record:
    rows = session.execute(
        select(
            Assignment.id,
            Assignment.run_id,
            Run.name,
            Assignment.rollout_id,
            Assignment.tier,
            Assignment.submitted_at,
            Assignment.labels_count,
            Assignment.cost,
        )
        .join(Run, Run.id == Assignment.run_id)
        .where(Assignment.person_id == person_id, Assignment.status == AssignmentStatus.submitted)
        .order_by(Assignment.submitted_at.desc(), Assignment.id)
        .limit(limit)
    ).all()
    unsure = unsure_counts(session, [r[0] for r in rows])
    submissions = [
        SubmittedRollout(a, run, name, rollout, tier, at, n or 0, unsure.get(a, 0), cost or 0.0)
        for a, run, name, rollout, tier, at, n, cost in rows
    ]
    count, labels = session.execute(
        select(func.count(), func.coalesce(func.sum(Assignment.labels_count), 0)).where(
            Assignment.person_id == person_id, Assignment.status == AssignmentStatus.submitted
        )
    ).one()
    unsure_total = session.scalar(
        select(func.count()).select_from(UnsureFrame).where(UnsureFrame.person_id == person_id)
    )
    earned = session.scalar(
        select(func.coalesce(func.sum(CostEntry.amount), 0.0)).where(
            CostEntry.person_id == person_id
        )
    )
    return Record(submissions, int(count), int(labels), int(unsure_total or 0), float(earned))


_TUTORIAL_PROGRESS = statement(
    "SELECT (SELECT COUNT(DISTINCT known_answer_id) FROM known_answer_responses"
    "  WHERE person_id = :person_id AND context = 'tutorial'),"
    " (SELECT COUNT(*) FROM known_answers WHERE purpose = 'practice')",
    columns="answered practice",
)


def tutorial_progress(session: Session | Connection, person_id: int) -> tuple[int, int]:
    """(practice frames this person has answered in the tutorial, practice frames there are).
    Takes a Connection too (the async handing-out of work reads it in a read transaction)."""
    row = connection_of(session).execute(_TUTORIAL_PROGRESS, {"person_id": person_id}).one()
    return int(row[0] or 0), int(row[1] or 0)


def tutorial_finished(session: Session, person_id: int) -> bool:
    answered, total = tutorial_progress(session, person_id)
    return total > 0 and answered >= total
