"""Labelling: leasing a roll-out (an assignment), its frames, and submitting its labels."""

from __future__ import annotations

import functools
import threading
from collections.abc import Sequence
from typing import Annotated, Any

import orjson
from cachetools import LRUCache
from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status
from sqlalchemy import Connection

from backend import metrics
from backend.api.deps import (
    CurrentUser,
    DatabaseDep,
    FrameStoreDep,
    LabellerUser,
    SettingsDep,
    readable_assignment,
)
from backend.api.errors import responses
from backend.api.json_body import json_body, request_body
from backend.api.schemas import (
    MAX_ID,
    AssignmentOut,
    HumanTierName,
    LabelsIn,
    SubmissionOut,
)
from backend.api.security import Principal
from backend.api.transactions import read_transaction, write_transaction
from backend.db import known_answers
from backend.db.errors import NotFound
from backend.db.history import tutorial_progress
from backend.db.labelling import (
    Submission,
    open_assignment,
    release_assignment,
    submit_labels,
    take_assignment,
)
from backend.db.models import Assignment, Role
from backend.db.rollouts import FrameRow, assignment_frames, frame_rows_by_id
from backend.db.session import connection_of, statement
from backend.sim.limits import CONTROL_NAMES

router = APIRouter(tags=["labelling"])

API_PREFIX = "/api/v1"
IMMUTABLE = "public, max-age=31536000, immutable"

AssignmentId = Annotated[str, Path(max_length=64, description="the assignment's uuid")]
FrameId = Annotated[int, Path(ge=1, le=MAX_ID, description="a frame's id")]


def frame_url(frame_id: int) -> str:
    return f"{API_PREFIX}/frames/{frame_id}.png"


def _frame_json(frame: FrameRow) -> dict[str, Any]:
    frame_id, t, state, control = frame
    return {
        "frame_id": frame_id,
        "t": t,
        "image_url": frame_url(frame_id),
        "state": dict(zip(CONTROL_NAMES, state, strict=True)),
        "policy_control": control,
    }


def assignment_json(
    assignment: Assignment,
    frames: Sequence[FrameRow],
    mixed: Sequence[tuple[int, FrameRow]] = (),
    context: Sequence[tuple[FrameRow, bool]] | None = None,
    resumed: bool | None = None,
) -> bytes:
    """The assignment as AssignmentOut's JSON (what every endpoint that shows one answers):
    the frames its tier labels (rollouts.assignment_frames) with `mixed`, (position, frame)
    pairs of known-answer frames from elsewhere (assignment_view), inserted among them; and,
    where those are some of a roll-out routed per state, the whole roll-out to be seen around
    them (`context_frames`, each with `to_label`). Built as a dict and written by orjson, not
    validated by AssignmentOut (which documents it): validating 100 frames costs more than the
    rest of handing out work."""
    if mixed:
        frames = known_answers.insert_mixed(list(frames), mixed)
    body = {
        "resumed": resumed,
        "assignment_id": assignment.id,
        "run_id": assignment.run_id,
        "rollout_id": assignment.rollout_id,
        "tier": assignment.tier,
        "status": assignment.status,
        "expires_at": assignment.expires_at.isoformat().replace("+00:00", "Z"),
        "frames": [_frame_json(f) for f in frames],
    }
    if context is not None:
        body["context_frames"] = [{**_frame_json(f), "to_label": mine} for f, mine in context]
    return orjson.dumps(body)


def assignment_view(
    connection: Connection, assignment: Assignment
) -> tuple[list[FrameRow], list[tuple[int, FrameRow]], list[tuple[FrameRow, bool]] | None]:
    """(frames, mixed, context) of an assignment for assignment_json: the frames of its roll-out
    its tier labels, the known-answer frames from elsewhere that it was handed out with, and the
    roll-out around them where that is more (assignment_frames)."""
    frames, context = assignment_frames(connection, assignment.rollout_id, assignment.tier)
    planned = known_answers.mixed_frame_positions(connection, assignment.id)
    mixed = []
    if planned:
        by_id = frame_rows_by_id(connection, [frame_id for _, frame_id in planned])
        mixed = [(pos, by_id[frame_id]) for pos, frame_id in planned]
    return frames, mixed, context


def lease_work(
    connection: Connection,
    person_id: int,
    tier: str,
    lease_seconds: float,
    run_id: int | None = None,
) -> tuple | None:
    """(assignment, frames, mixed, context, resumed) for assignment_json: a new lease, or the
    person's own open assignment (take_assignment), with its known-answer frames; None: no
    work.

    One short write transaction: the lease, the known-answer frames, and the frames read back
    (a second, read transaction would cost more than the read)."""
    taken = take_assignment(connection, person_id, tier, lease_seconds, run_id=run_id)
    if taken is None:
        return None
    assignment, resumed = taken
    if resumed:  # shown as first handed out (frames mixed in before ka02 included)
        frames, mixed, context = assignment_view(connection, assignment)
    else:  # a new assignment's known answers are its own frames: nothing mixed in
        frames, context = assignment_frames(connection, assignment.rollout_id, tier)
        mixed = []
        known_answers.mix_into_new_assignment(connection, assignment)
    return assignment, frames, mixed, context, resumed


def _labelling_tier(user: Principal, tier: str | None) -> str:
    if user.role == Role.admin:
        if tier is None:
            raise HTTPException(
                422, detail="admins name the tier to label for: ?tier=crowd or ?tier=expert"
            )
        return tier
    if tier is not None and tier != user.tier:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            detail=f"your labels count for the {user.tier} tier, not {tier}",
        )
    return user.tier


@router.post(
    "/assignments",
    status_code=201,
    response_model=AssignmentOut,
    summary="Lease the next roll-out waiting for the caller's tier, or give back the caller's "
    "own open one (204: no work)",
    description="One person holds at most one open assignment per tier: while they hold one "
    "(same tier; same run when `run_id` is given), it is returned again (`resumed`: true), "
    "with the time left on its lease, instead of a new one. 409 if it is of another run than "
    "`run_id`. A new assignment of a budgeted run reserves its cost until it is submitted, "
    "released or its lease runs out.",
    responses={
        204: {"description": "no work for this tier now; ask again later"},
        **responses(401, 403, 409, 422, 503, 507),
    },
)
async def post_assignment(
    user: LabellerUser,
    db: DatabaseDep,
    settings: SettingsDep,
    tier: Annotated[
        HumanTierName | None,
        Query(
            description="the tier to label for: by role for crowd and expert; admins must name it"
        ),
    ] = None,
    run_id: Annotated[
        int | None, Query(ge=1, le=MAX_ID, description="only this run's work")
    ] = None,
) -> AssignmentOut | Response:
    tier = _labelling_tier(user, tier)
    if settings.require_tutorial and user.role != Role.admin:
        answered, total = await read_transaction(
            db, functools.partial(tutorial_progress, person_id=user.id)
        )
        if not (total > 0 and answered >= total):
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                detail="finish the tutorial first (/tutorial): "
                f"{answered} of {total or 'its'} practice frames answered",
            )

    leased = await write_transaction(
        db,
        functools.partial(
            lease_work,
            person_id=user.id,
            tier=tier,
            lease_seconds=settings.assignment_lease_seconds,
            run_id=run_id,
        ),
    )
    if leased is None:
        return Response(status_code=status.HTTP_204_NO_CONTENT)
    # 201 either way: v1 clients take any 201 as their assignment to label.
    return Response(assignment_json(*leased), status_code=201, media_type="application/json")


@router.get(
    "/assignments/current",
    response_model=AssignmentOut,
    summary="The caller's own open assignment, to resume it on another device (204: none)",
    description="Active, with its lease not run out; for the caller's tier (admins: `tier` "
    "if given, else any). Reading it does not renew the lease.",
    responses={
        204: {"description": "the caller holds no open assignment"},
        **responses(401, 403, 503),
    },
)
def get_current_assignment(
    user: LabellerUser,
    db: DatabaseDep,
    tier: Annotated[
        HumanTierName | None,
        Query(description="the tier: by role for crowd and expert; admins may name one"),
    ] = None,
) -> AssignmentOut | Response:
    if user.role != Role.admin:
        tier = _labelling_tier(user, tier)
    with db.connection(write=False) as connection:
        assignment = open_assignment(connection, user.id, tier)
        if assignment is None:
            return Response(status_code=status.HTTP_204_NO_CONTENT)
        body = assignment_json(assignment, *assignment_view(connection, assignment), resumed=True)
    return Response(body, media_type="application/json")


@router.post(
    "/assignments/{assignment_id}/release",
    status_code=204,
    response_class=Response,
    summary="Give one of your assignments back: its roll-out goes back to the queue at once",
    description="Nothing is charged, and a budgeted run's reservation for it ends. Releasing "
    "one already released or whose lease ran out answers 204 too; someone else's or a "
    "submitted one → 409.",
    responses=responses(401, 403, 404, 409, 422, 503, 507),
)
async def post_release(
    assignment_id: AssignmentId, user: LabellerUser, db: DatabaseDep
) -> Response:
    released = await write_transaction(
        db,
        functools.partial(release_assignment, assignment_id=assignment_id, person_id=user.id),
    )
    if released is not None:  # the assignment's tier; None: already released or lapsed
        metrics.lease_released(released)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/assignments/{assignment_id}",
    response_model=AssignmentOut,
    summary="One of the caller's assignments again (admins: anyone's)",
    responses=responses(401, 403, 404, 422, 503),
)
def get_one_assignment(assignment_id: AssignmentId, user: CurrentUser, db: DatabaseDep) -> Response:
    with db.session(write=False) as session:
        assignment = readable_assignment(session, assignment_id, user)
        body = assignment_json(assignment, *assignment_view(connection_of(session), assignment))
    return Response(body, media_type="application/json")


_TIER_OF = statement("SELECT tier FROM assignments WHERE id = :id", columns="tier")


@router.post(
    "/assignments/{assignment_id}/labels",
    status_code=201,
    response_model=SubmissionOut,
    summary="Submit one label per frame of the assignment; the same body again answers 200",
    responses={
        200: {
            "model": SubmissionOut,
            "description": "the same body was submitted before; nothing charged",
        },
        **responses(401, 403, 404, 409, 413, 422, 503, 507),
    },
    openapi_extra=request_body(LabelsIn),
)
async def post_labels(
    assignment_id: AssignmentId,
    request: Request,
    user: LabellerUser,
    db: DatabaseDep,
) -> Response:
    body = await json_body(request, LabelsIn)
    labels = [(label.frame_id, label.control) for label in body.labels]
    unsure = {label.frame_id for label in body.labels if label.unsure}

    def submit(connection: Connection) -> tuple[Submission, str]:
        # Answers to the known-answer frames mixed into this assignment are recorded (quality
        # scores), not stored as labels; the rest is the charged submission, less the frames
        # the person could not tell (recorded, not stored or charged as labels).
        real = known_answers.take_known_answer_labels(
            connection, assignment_id, user.id, labels, unsure
        )
        submission = submit_labels(connection, assignment_id, user.id, real, unsure=unsure)
        # For the metrics: an admin labels for the tier the assignment was leased for.
        if user.tier is not None:
            return submission, user.tier
        return submission, connection.execute(_TIER_OF, {"id": assignment_id}).scalar_one()

    submission, tier = await write_transaction(db, submit)
    metrics.submission(tier, submission.created, submission.labels)
    # A Response, not the model: validating the return value costs more than building it
    # (SubmissionOut documents it).
    out = {
        "assignment_id": submission.assignment_id,
        "labels": submission.labels,
        "cost": submission.cost,
    }
    return Response(
        orjson.dumps(out),
        status_code=status.HTTP_201_CREATED if submission.created else status.HTTP_200_OK,
        media_type="application/json",
    )


_IMAGE_KEY = statement("SELECT image_key FROM frames WHERE id = :id", columns="image_key")


class FrameKeyCache:
    """frame id -> content key; frames never change, so this cache is never stale."""

    def __init__(self, max_size: int = 200_000):
        self._keys: LRUCache[int, str] = LRUCache(maxsize=max_size)
        self._lock = threading.Lock()  # cachetools' caches are not thread-safe

    def peek(self, frame_id: int) -> str | None:
        with self._lock:
            return self._keys.get(frame_id)

    def load(self, connection: Connection, frame_id: int) -> str:
        """Read the frame's key (NotFound if there is no such frame) and cache it."""
        key = connection.execute(_IMAGE_KEY, {"id": frame_id}).scalar()
        if key is None:
            raise NotFound(f"no frame {frame_id}")
        with self._lock:
            self._keys[frame_id] = key
        return key


@router.get(
    "/frames/{frame_id}.png",
    response_class=Response,
    summary="A frame's 250x250 PNG (immutable: cache it forever)",
    responses={
        200: {"content": {"image/png": {}}, "description": "the PNG"},
        304: {"description": "not modified (If-None-Match matched the ETag)"},
        **responses(401, 404, 422, 503),
    },
)
async def get_frame_png(
    frame_id: FrameId, request: Request, user: CurrentUser, db: DatabaseDep, store: FrameStoreDep
) -> Response:
    # async: the hot path is two dict lookups and reading a small, page-cached file; only a
    # frame id not seen before costs a database query.
    keys: FrameKeyCache = request.app.state.frame_keys
    key = keys.peek(frame_id) or await read_transaction(
        db, functools.partial(keys.load, frame_id=frame_id)
    )
    etag = f'"{key}"'
    headers = {"Cache-Control": IMMUTABLE, "ETag": etag}
    if etag in request.headers.get("if-none-match", ""):
        return Response(status_code=status.HTTP_304_NOT_MODIFIED, headers=headers)
    try:
        data = store.read(key)
    except FileNotFoundError:
        raise NotFound(f"frame {frame_id}'s image is missing from the store") from None
    return Response(content=data, media_type="image/png", headers=headers)
