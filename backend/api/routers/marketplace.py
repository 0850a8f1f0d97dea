"""The labelling page's endpoints for marketplace workers (MTurk, Prolific).

A marketplace's link opens the labelling page (backend/api/pages/marketplace.py), which signs the
worker in and opens their marketplace session. The page then leases its roll-out here, so the
lease is bound to that session (one roll-out per MTurk assignment or Prolific session), and,
once the labels are in (POST /assignments/{id}/labels, as for everyone), asks here how to hand
the work back: the form to post to MTurk's externalSubmit, or Prolific's completion URL.
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, Path, Response, status
from pydantic import BaseModel, Field

from backend.api.deps import DatabaseDep, SettingsDep, require_role
from backend.api.errors import responses
from backend.api.routers.labelling import assignment_json, lease_work
from backend.api.schemas import MAX_ID, AssignmentOut
from backend.api.security import Principal
from backend.db.errors import Conflict
from backend.db.history import tutorial_progress
from backend.db.marketplaces import (
    CROWD_ROLE,
    MTURK_SUBMIT_PATH,
    bind_assignment,
    complete_session,
    completion_code,
    prolific_redirect,
    receipt,
    session_of,
    submitted_assignment,
)

router = APIRouter(tags=["marketplaces"])

CrowdUser = Annotated[Principal, Depends(require_role(CROWD_ROLE))]
SessionId = Annotated[int, Path(ge=1, le=MAX_ID, description="the marketplace session's id")]


class CompletionOut(BaseModel):
    """How the page hands the work back to the marketplace."""

    marketplace: Literal["mturk", "prolific"]
    external_id: str = Field(description="MTurk's assignmentId, or Prolific's SESSION_ID")
    assignment_id: str = Field(description="Ladder's assignment (the roll-out labelled)")
    labels: int
    cost: float
    action: str | None = Field(
        default=None, description="mturk: the form's target, turkSubmitTo + /mturk/externalSubmit"
    )
    fields: dict[str, str] = Field(
        default_factory=dict, description="mturk: the form's fields (assignmentId first)"
    )
    redirect: str | None = Field(default=None, description="prolific: the completion URL")


@router.post(
    "/marketplace/sessions/{session_id}/assignment",
    status_code=201,
    response_model=AssignmentOut,
    summary="Lease the roll-out of one of your marketplace sessions (204: no work)",
    description="As POST /assignments for the session's run, and bound to the session: one "
    "roll-out per MTurk assignment or Prolific session. The same one again while it is open; "
    "409 once the session's roll-out is submitted.",
    responses={204: {"description": "no work now"}, **responses(401, 403, 404, 409, 422, 503)},
)
def lease_for_session(
    session_id: SessionId, user: CrowdUser, db: DatabaseDep, settings: SettingsDep
) -> Response:
    if settings.require_tutorial:
        with db.session(write=False) as session:
            answered, total = tutorial_progress(session, user.id)
        if not (total > 0 and answered >= total):
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                detail="finish the tutorial first (/tutorial): "
                f"{answered} of {total or 'its'} practice frames answered",
            )
    with db.session() as session:
        found = session_of(session, session_id, user.id)
        if submitted_assignment(session, found) is not None:
            raise Conflict(
                "this session's roll-out is submitted already; send it back to the marketplace"
            )
        leased = lease_work(
            session.connection(),
            user.id,
            CROWD_ROLE,
            settings.assignment_lease_seconds,
            run_id=found.run_id,
        )
        if leased is None:
            return Response(status_code=status.HTTP_204_NO_CONTENT)
        bind_assignment(session, found, leased[0].id)
        body = assignment_json(*leased)
    return Response(body, status_code=201, media_type="application/json")


@router.post(
    "/marketplace/sessions/{session_id}/complete",
    response_model=CompletionOut,
    summary="Close one of your marketplace sessions once its labels are in; how to report back",
    description="mturk: the form to post to turkSubmitTo/mturk/externalSubmit (assignmentId, "
    "and Ladder's assignment, labels and a receipt the requester can check); prolific: the "
    "completion URL with the run's completion code. The same answer again on a retry; 409 "
    "before the session's roll-out is submitted, or without a Prolific completion code.",
    responses=responses(401, 403, 404, 409, 422, 503),
)
def complete(
    session_id: SessionId, user: CrowdUser, db: DatabaseDep, settings: SettingsDep
) -> CompletionOut:
    with db.session() as session:
        found = session_of(session, session_id, user.id)
        assignment = complete_session(session, found)
        out = CompletionOut(
            marketplace=found.marketplace,
            external_id=found.external_id,
            assignment_id=assignment.id,
            labels=assignment.labels_count or 0,
            cost=assignment.cost or 0.0,
        )
        if found.marketplace == "mturk":
            out.action = f"{found.submit_to}{MTURK_SUBMIT_PATH}"
            out.fields = {
                "assignmentId": found.external_id,
                "ladderAssignment": assignment.id,
                "labels": str(out.labels),
                "receipt": receipt(settings.secret, found),
            }
            return out
        code = completion_code(session, found.run_id, settings.prolific_completion_code)
        if code is None:
            raise Conflict(
                "this study has no Prolific completion code (ladder marketplace configure); "
                "your labels are saved: tell the researcher"
            )
        out.redirect = prolific_redirect(code)
        return out
