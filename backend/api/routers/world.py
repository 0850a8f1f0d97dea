"""GET /api/v1/world: the robot's geometry, units and bounds, for pages and clients that draw it.

Everything comes from backend.sim (camera.geometry_description, limits): the labelling page
draws the arm and enforces the per-step bounds from this answer and retypes no number.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from pydantic import BaseModel, Field

from backend.api.deps import CurrentUser
from backend.api.errors import responses
from backend.sim import camera, limits

router = APIRouter(tags=["world"])


class WorldOut(BaseModel):
    control_names: list[str] = Field(description="order of every 4-vector (state, control)")
    step_bounds: list[float] = Field(description="|control_i| <= step_bounds[i], physical units")
    joint_limits: list[list[float]] = Field(description="[lo, hi] of each state component")
    steps_per_rollout: int = Field(description="T, frames in one roll-out")
    image_size: int = Field(description="frames are image_size x image_size RGB")
    geometry: dict[str, Any] = Field(description="camera and arm constants (camera.py, robot.py)")


def world_description() -> WorldOut:
    return WorldOut(
        control_names=list(limits.CONTROL_NAMES),
        step_bounds=limits.STEP_BOUNDS.tolist(),
        joint_limits=limits.JOINT_LIMITS.tolist(),
        steps_per_rollout=limits.T,
        image_size=limits.IMAGE_SIZE,
        geometry=camera.geometry_description(),
    )


@router.get(
    "/world",
    response_model=WorldOut,
    summary="Robot geometry, units and per-step bounds",
    responses=responses(401, 503),
)
def get_world(user: CurrentUser) -> WorldOut:
    return world_description()
