"""GET /api/v1/me/submissions: the caller's own submitted roll-outs and earnings (the page
/history shows them), and whether the tutorial is finished (LADDER_REQUIRE_TUTORIAL)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from pydantic import BaseModel, Field

from backend.api.deps import CurrentUser, DatabaseDep
from backend.api.errors import responses
from backend.db.history import SubmittedRollout, record_of, tutorial_progress

router = APIRouter(tags=["people"])


class TutorialOut(BaseModel):
    answered: int = Field(description="practice frames answered in the tutorial")
    total: int = Field(description="practice frames there are")
    finished: bool


class HistoryOut(BaseModel):
    username: str
    role: str
    earned: float = Field(description="the cost ledger's charges for this person's labels")
    rollouts: int = Field(description="roll-outs submitted (all, not only those listed)")
    labels: int
    unsure: int
    tutorial: TutorialOut
    submissions: list[SubmittedRollout] = Field(description="newest first, at most `limit`")


@router.get(
    "/me/submissions",
    response_model=HistoryOut,
    summary="The caller's own submitted roll-outs, labels and earnings",
    responses=responses(401, 422, 503),
)
def my_submissions(
    user: CurrentUser,
    db: DatabaseDep,
    limit: Annotated[int, Query(ge=1, le=1000, description="at most this many rows")] = 100,
) -> HistoryOut:
    with db.session(write=False) as session:
        record = record_of(session, user.id, limit)
        answered, total = tutorial_progress(session, user.id)
    return HistoryOut(
        username=user.username,
        role=user.role,
        earned=record.earned,
        rollouts=record.rollouts,
        labels=record.labels,
        unsure=record.unsure,
        tutorial=TutorialOut(
            answered=answered, total=total, finished=total > 0 and answered >= total
        ),
        submissions=record.submissions,
    )
