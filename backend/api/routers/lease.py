"""POST /api/v1/assignments/{assignment_id}/renew: keep a lease alive while someone is working.

The labelling page calls it every minute or so, so a person with the page open never loses their
roll-out, and a closed tab lets the lease run out and the roll-out go back to the queue. An
assignment that has expired (or was handed to someone else meanwhile) cannot be renewed: 409.
"""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Annotated

from fastapi import APIRouter, Path
from pydantic import BaseModel
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.api.deps import DatabaseDep, LabellerUser, SettingsDep
from backend.api.errors import responses
from backend.db.base import utcnow
from backend.db.errors import Conflict, NotFound
from backend.db.labelling import check_assignment_id
from backend.db.models import Assignment, AssignmentStatus, LabelTask

router = APIRouter(tags=["labelling"])

# A tab left open must not hold a roll-out for ever: renewals stop this many lease lengths after
# the assignment was handed out (30 min leases: 4 hours), and the roll-out goes back to the queue.
MAX_HOLD_LEASES = 8

AssignmentId = Annotated[str, Path(max_length=64, description="the assignment's uuid")]


class RenewOut(BaseModel):
    assignment_id: str
    status: str
    expires_at: datetime


def renew_assignment(
    session: Session, assignment_id: str, person_id: int, lease_seconds: float
) -> Assignment:
    """Extend an active assignment's lease (and its task's) to now + lease_seconds.

    NotFound for an unknown id; Conflict if it is someone else's, submitted, expired, or held
    for MAX_HOLD_LEASES lease lengths already. Call
    inside a write session: on SQLite it serialises with claims; on PostgreSQL the task row is
    locked first (the row claims lock), then the assignment re-read, so a claim that took the
    task meanwhile is seen (it marked this assignment expired).
    """
    now = utcnow()
    check_assignment_id(assignment_id)  # NotFound before a query sees it (NUL: 500 on PostgreSQL)
    assignment = session.get(Assignment, assignment_id)
    if assignment is None:
        raise NotFound(f"no assignment {assignment_id}")
    if assignment.person_id != person_id:
        raise Conflict(f"assignment {assignment_id} belongs to someone else")
    query = select(LabelTask).where(LabelTask.id == assignment.task_id)
    if session.get_bind().dialect.name == "postgresql":
        query = query.with_for_update()
    task = session.scalars(query).one()
    session.refresh(assignment)
    if assignment.status == AssignmentStatus.submitted:
        raise Conflict(f"assignment {assignment_id} is already submitted")
    if assignment.status != AssignmentStatus.active or assignment.expires_at <= now:
        raise Conflict(f"assignment {assignment_id} expired at {assignment.expires_at.isoformat()}")
    limit = assignment.created_at + timedelta(seconds=MAX_HOLD_LEASES * lease_seconds)
    if now >= limit:
        raise Conflict(
            f"assignment {assignment_id} has been held since {assignment.created_at.isoformat()}, "
            f"the longest a lease is renewed ({MAX_HOLD_LEASES} leases); it expires at "
            f"{assignment.expires_at.isoformat()}"
        )
    expires = min(now + timedelta(seconds=lease_seconds), limit)
    assignment.expires_at = expires
    task.lease_expires_at = expires
    session.flush()
    return assignment


@router.post(
    "/assignments/{assignment_id}/renew",
    response_model=RenewOut,
    summary="Extend the lease of one of your active assignments by the lease length",
    responses=responses(401, 403, 404, 409, 422, 503),
)
def renew(
    assignment_id: AssignmentId, user: LabellerUser, db: DatabaseDep, settings: SettingsDep
) -> RenewOut:
    with db.session() as session:
        a = renew_assignment(session, assignment_id, user.id, settings.assignment_lease_seconds)
        return RenewOut(assignment_id=a.id, status=a.status, expires_at=a.expires_at)
