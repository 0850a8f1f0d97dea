"""Request and response bodies of the REST API (API.md). What a client sends and what it gets
back are separate types; run settings are the run specification itself (RunCreate = RunSpec), so
the body, the stored run and the algorithm validate alike."""

from __future__ import annotations

from datetime import datetime
from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, model_validator

from backend.db.models import AssignmentStatus, Role, RunStatus
from backend.db.people import MAX_PASSWORD_LENGTH, MIN_PASSWORD_LENGTH, USERNAME_PATTERN
from backend.db.schemas import RunCreate, TierName, TierSetting
from backend.sim.limits import CONTROL_NAMES
from backend.supervisors.tiers import HUMAN_TIERS

MAX_ID = 2**31 - 1  # ids are 32-bit integers on every backend


def values_of(values: type[StrEnum] | tuple[StrEnum, ...]) -> Any:
    """A Literal of enum values: in the OpenAPI document and a 422's detail the same list of
    strings as before (an enum type would be a $ref there, and its own error type)."""
    return Literal[tuple(v.value for v in values)]  # type: ignore[valid-type]


RoleName = values_of(Role)
RunStatusName = values_of(RunStatus)
AssignmentStatusName = values_of(AssignmentStatus)
HumanTierName = values_of(HUMAN_TIERS)

Id = Annotated[int, Field(ge=1, le=MAX_ID)]
# A control component is a JSON number: strict, so "0.1" and false are refused rather than
# coerced (a JSON integer is still a number). Bounds and NaN are the service's check.
ControlNumber = StrictFloat

__all__ = ["RunCreate", "TierSetting"]


class ErrorOut(BaseModel):
    detail: Any = Field(description="a message, or for 422 a list of {loc, msg, type}")


class TokenOut(BaseModel):
    access_token: str
    token_type: Literal["bearer"] = "bearer"
    expires_in: int = Field(description="seconds until the token expires")


class UserOut(BaseModel):
    username: str
    role: RoleName
    tier: TierName | None = Field(
        default=None, description="the tier this person's labels count for"
    )


class AccountOut(UserOut):
    """An account as admins see it (GET/PATCH /users)."""

    disabled: bool = Field(description="a disabled account cannot sign in; its tokens are refused")


class UserCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    username: str = Field(pattern=USERNAME_PATTERN, max_length=64)
    password: str = Field(min_length=MIN_PASSWORD_LENGTH, max_length=MAX_PASSWORD_LENGTH)
    role: RoleName


class UserPatch(BaseModel):
    model_config = ConfigDict(extra="forbid")

    disabled: bool | None = Field(
        default=None, strict=True, description="true: tokens refused, no sign-in"
    )
    password: str | None = Field(
        default=None,
        min_length=MIN_PASSWORD_LENGTH,
        max_length=MAX_PASSWORD_LENGTH,
        description="a new password; the account's existing tokens stop working",
    )

    @model_validator(mode="after")
    def _something(self) -> UserPatch:
        if self.disabled is None and self.password is None:
            raise ValueError("give disabled and/or password")
        return self


class TierSettingOut(BaseModel):
    tier: TierName
    demos: int
    cost_per_demo: float | None = None


class RunOut(BaseModel):
    id: int
    name: str
    status: RunStatusName
    current_tier: TierName | None
    round: int
    tiers: list[TierSettingOut]
    strategy: str
    epsilon: float
    rollouts_per_round: int
    seed: int
    max_rounds_per_tier: int = Field(description="K: most DAgger rounds per tier")
    beta: float
    budget: float | None
    options: dict[str, Any] = Field(
        description="every other setting of the run specification (RunSpec), defaults filled in"
    )
    error: str | None
    created_at: datetime
    updated_at: datetime


class TierCostOut(BaseModel):
    labels: int
    demos: int
    cost: float


class CostsOut(BaseModel):
    total: float
    by_tier: dict[str, TierCostOut]


class ScoreOut(BaseModel):
    policy_version: int
    tier: str
    round: int
    cumulative_cost: float
    score: float = Field(description="mean outcome (0-2) over the test set")
    score_fraction: float = Field(description="score / 2")
    outcomes: list[int]
    created_at: datetime


class StateOut(BaseModel):
    rotation: float
    extension: float
    gripper: float
    turntable: float


class FrameOut(BaseModel):
    frame_id: int
    t: int
    image_url: str
    state: StateOut
    policy_control: list[float] = Field(min_length=4, max_length=4)


class ContextFrameOut(FrameOut):
    to_label: bool = Field(description="whether this frame is one of the assignment's `frames`")


class AssignmentOut(BaseModel):
    assignment_id: str
    run_id: int
    rollout_id: int
    tier: TierName
    status: AssignmentStatusName
    expires_at: datetime
    frames: list[FrameOut]
    resumed: bool | None = Field(
        None,
        description="POST /assignments and GET /assignments/current: true when this is the "
        "caller's own open assignment given back (handed to them earlier, e.g. on another "
        "device), false when it was handed out just now; null elsewhere",
    )
    context_frames: list[ContextFrameOut] | None = Field(
        None,
        description="only where the run labels per state and this tier labels some of the "
        "roll-out's frames: the whole roll-out in time order, to be seen around `frames` (the "
        "others went to another tier, or need no label); absent otherwise",
    )


class LabelIn(BaseModel):
    """Bounds, NaN and infinity are checked by the service (schemas.check_control) in one pass,
    answering 422 with loc [body, labels, i, control] and the component named."""

    frame_id: Id
    control: list[ControlNumber] = Field(
        description=f"4 floats {list(CONTROL_NAMES)}, physical units, within the step bounds "
        "(|rotation|, |turntable| <= 0.2618 rad, |extension| <= 0.01 m, |gripper| <= 0.005 m)",
        min_length=4,
        max_length=4,
    )
    unsure: StrictBool = Field(
        default=False,
        description="true: the labeller could not tell what the robot should do on this frame "
        '("I can\'t tell"). The frame still needs its entry and a valid control, but that '
        "control is not stored as a label: it is recorded as unsure, left out of datasets and "
        "training, and not charged (the answer's `labels` and `cost` count only the labels "
        "stored).",
    )


class LabelsIn(BaseModel):
    labels: list[LabelIn] = Field(min_length=1, max_length=10_000)


class SubmissionOut(BaseModel):
    assignment_id: str
    labels: int
    cost: float
