"""The tutorial's JSON endpoints: a virtual robot to practise on, and known-answer practice frames.

- POST /api/v1/tutorial/sim/reset, /step: the signed-in person's own virtual robot, moved
  through the real simulator by their corrections (backend.api.virtual_robot).
- GET /api/v1/tutorial/practice: frames whose simulated expert's answer is known
  (backend.db.known_answers), built on first use.
- POST /api/v1/tutorial/practice/{id}/answer: the person's answer, judged against the expert's.
"""

from __future__ import annotations

import threading
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, Path, Request, status
from pydantic import BaseModel, Field

from backend.api.deps import CurrentUser, DatabaseDep, FrameStoreDep
from backend.api.schemas import ControlNumber, ErrorOut
from backend.api.virtual_robot import VirtualRobots
from backend.db import known_answers as ka
from backend.db.schemas import check_control
from backend.sim import limits
from backend.sim.seeds import MAX_SEED

router = APIRouter(prefix="/tutorial", tags=["tutorial"])
_build_lock = threading.Lock()


async def robots_of(request: Request) -> VirtualRobots:
    """This app's virtual robots (per app: person ids belong to its database)."""
    return request.app.state.virtual_robots


RobotsDep = Annotated[VirtualRobots, Depends(robots_of)]
PRACTICE_FRAMES = 6

_ERRORS = {401: {"model": ErrorOut}, 403: {"model": ErrorOut}, 422: {"model": ErrorOut}}


class StateOut(BaseModel):
    rotation: float
    extension: float
    gripper: float
    turntable: float


def _state(values) -> StateOut:
    return StateOut(**{n: float(v) for n, v in zip(limits.CONTROL_NAMES, values, strict=True)})


class SimResetIn(BaseModel):
    seed: int | None = Field(
        default=None, ge=0, le=MAX_SEED, description="scene seed; random if absent"
    )


class SimStepIn(BaseModel):
    control: list[ControlNumber] = Field(
        description="[d_rotation_rad, d_extension_m, d_gripper_m, d_turntable_rad]"
    )


class SimFrameOut(BaseModel):
    simulated: Literal[True] = True
    seed: int
    step: int = Field(description="control steps taken")
    max_steps: int
    done: bool
    state: StateOut
    outcome: int = Field(description="0/1/2 for the current state")
    outcome_text: str
    image_url: str = Field(description="the rendered frame, as a data: URL (PNG)")


def _sim_out(view) -> SimFrameOut:
    return SimFrameOut(
        seed=view.seed,
        step=view.step,
        max_steps=view.max_steps,
        done=view.done,
        state=_state(view.state),
        outcome=view.outcome,
        outcome_text=view.outcome_text,
        image_url=view.image_url,
    )


@router.post(
    "/sim/reset",
    response_model=SimFrameOut,
    summary="Start the virtual robot over",
    responses=_ERRORS,
)
def sim_reset(body: SimResetIn, user: CurrentUser, robots: RobotsDep) -> SimFrameOut:
    return _sim_out(robots.reset(user.id, body.seed))


@router.post(
    "/sim/step",
    response_model=SimFrameOut,
    summary="Move the virtual robot by one control",
    responses={
        **_ERRORS,
        404: {"model": ErrorOut, "description": "no robot yet: reset first"},
        409: {"model": ErrorOut, "description": "the episode is over"},
    },
)
def sim_step(body: SimStepIn, user: CurrentUser, robots: RobotsDep) -> SimFrameOut:
    try:
        control = check_control(body.control)
    except ValueError as exc:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            detail=[{"loc": ["body", "control"], "msg": str(exc), "type": "value_error"}],
        ) from None
    try:
        return _sim_out(robots.step(user.id, control))
    except KeyError:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, detail="no virtual robot yet; reset it first"
        ) from None
    except ValueError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=str(exc)) from None


class PracticeFrameOut(BaseModel):
    id: int = Field(description="the practice frame's id (for /answer)")
    frame_id: int
    image_url: str
    state: StateOut
    policy_control: list[float] = Field(description="the starting correction, as a policy's")


class PracticeOut(BaseModel):
    source: Literal["sim_expert"] = "sim_expert"
    simulated: Literal[True] = Field(
        default=True, description="the answers are a simulated expert's"
    )
    tolerance: float = Field(description="agreement threshold on the normalised distance")
    items: list[PracticeFrameOut]


class AnswerIn(BaseModel):
    control: list[ControlNumber]


class AnswerOut(BaseModel):
    id: int
    agrees: bool
    distance: float = Field(
        description="normalised mean squared difference over rotation, extension"
    )
    tolerance: float
    control: list[float]
    expert_control: list[float]
    source: Literal["sim_expert"] = "sim_expert"
    message: str


def ensure_practice_frames(db, store) -> None:
    """Build the known-answer set on first use; the planner runs outside any transaction."""
    with db.session(write=False) as session:
        if ka.list_known_answers(session):
            return
    with _build_lock:
        with db.session(write=False) as session:
            if ka.list_known_answers(session):
                return
        generated = ka.generate_frames(PRACTICE_FRAMES)
        with db.session() as session:
            if not ka.list_known_answers(session):
                ka.add_known_answers(session, store, generated)


@router.get(
    "/practice",
    response_model=PracticeOut,
    summary="Practice frames with known answers",
    responses=_ERRORS,
)
def practice(user: CurrentUser, db: DatabaseDep, store: FrameStoreDep) -> PracticeOut:
    ensure_practice_frames(db, store)
    with db.session(write=False) as session:
        items = [
            PracticeFrameOut(
                id=answer.id,
                frame_id=frame.id,
                image_url=f"/api/v1/frames/{frame.id}.png",
                state=_state(frame.state),
                policy_control=list(frame.policy_control),
            )
            for answer, frame in ka.known_answer_frames(session)
        ]
    return PracticeOut(tolerance=ka.AGREEMENT_TOLERANCE, items=items)


@router.post(
    "/practice/{practice_id}/answer",
    response_model=AnswerOut,
    summary="Answer a practice frame; get the simulated expert's answer",
    responses={**_ERRORS, 404: {"model": ErrorOut}},
)
def answer(
    body: AnswerIn,
    user: CurrentUser,
    db: DatabaseDep,
    practice_id: int = Path(ge=1, le=2**31 - 1),
) -> AnswerOut:
    try:
        check_control(body.control)
    except ValueError as exc:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            detail=[{"loc": ["body", "control"], "msg": str(exc), "type": "value_error"}],
        ) from None
    with db.session() as session:
        verdict = ka.answer_in_tutorial(session, practice_id, user.id, body.control)
    return AnswerOut(
        id=practice_id,
        agrees=verdict.agrees,
        distance=verdict.distance,
        tolerance=ka.AGREEMENT_TOLERANCE,
        control=verdict.control,
        expert_control=verdict.expert_control,
        message=ka.feedback_message(verdict),
    )
