"""Admin controls of online runs (pause, resume, cancel, budget), their rounds, and the worker's
jobs, dead ones included. Additions to API.md; the worker (worker/) acts on what these set."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query
from pydantic import BaseModel, ConfigDict, Field

from backend.api.deps import AdminUser, DatabaseDep
from backend.api.errors import responses
from backend.api.routers.runs import run_out
from backend.api.schemas import MAX_ID, RunOut, values_of
from backend.db.jobs import list_jobs
from backend.db.models import JobStatus
from backend.db.online import (
    cancel_run,
    get_run_loop,
    pause_run,
    resume_run,
    set_budget,
)
from backend.db.runs import get_run

router = APIRouter(tags=["run control"])

RunId = Annotated[int, Path(ge=1, le=MAX_ID, description="a run's id")]
JobStatusName = values_of(JobStatus)


class BudgetIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    budget: float | None = Field(
        ge=0,
        le=1e12,
        allow_inf_nan=False,
        description="total cost the run may spend (ledger units); null lifts the budget",
    )


class RoundOut(BaseModel):
    tier: str
    round: int = Field(description="round within the tier, from 1")
    global_round: int = Field(description="round within the run, from 1")
    demos: int
    labels: int
    loss: float | None = Field(
        description="policy's mean loss against the tier before retraining; null when the "
        "round kept no label (every one rejected in review or 'I can't tell')"
    )
    cost: float
    cumulative_cost: float
    policy_version: int
    dataset_size: int
    agreement_labels: int
    train_loss: float | None
    rollout_outcome: float
    advance: str | None = Field(description="why the run moved up a tier after this round")
    left_out: int = Field(0, description="frames whose labels were rejected or 'I can't tell'")
    trained: bool = Field(True, description="false: no label kept, the policy was not retrained")


class RunProgressOut(BaseModel):
    run_id: int
    status: str
    finished: bool = Field(description="no more rounds will be planned")
    stopped: str | None = Field(description="why the run ended early (budget), if it did")
    round_in_flight: dict[str, Any] | None = Field(
        description="the round being rolled out or labelled: tier, round, demos"
    )
    rounds: list[RoundOut]


class JobOut(BaseModel):
    id: int
    kind: str
    run_id: int | None
    status: JobStatusName
    attempts: int
    max_attempts: int
    payload: dict[str, Any]
    result: dict[str, Any] | None
    last_error: str | None
    lease_owner: str | None
    lease_expires_at: datetime | None
    run_after: datetime
    created_at: datetime
    updated_at: datetime
    finished_at: datetime | None


@router.post(
    "/runs/{run_id}/pause",
    response_model=RunOut,
    summary="Pause a run: no worker jobs, no labelling work handed out (admin)",
    responses=responses(401, 403, 404, 409, 422, 503),
)
def post_pause(run_id: RunId, user: AdminUser, db: DatabaseDep) -> RunOut:
    with db.session() as session:
        return run_out(pause_run(session, run_id))


@router.post(
    "/runs/{run_id}/resume",
    response_model=RunOut,
    summary="Resume a paused run (admin)",
    responses=responses(401, 403, 404, 409, 422, 503),
)
def post_resume(run_id: RunId, user: AdminUser, db: DatabaseDep) -> RunOut:
    with db.session() as session:
        return run_out(resume_run(session, run_id))


@router.post(
    "/runs/{run_id}/cancel",
    response_model=RunOut,
    summary="Cancel a run for good (admin)",
    responses=responses(401, 403, 404, 409, 422, 503),
)
def post_cancel(run_id: RunId, user: AdminUser, db: DatabaseDep) -> RunOut:
    with db.session() as session:
        return run_out(cancel_run(session, run_id))


@router.patch(
    "/runs/{run_id}/budget",
    response_model=RunOut,
    summary="Set or lift a run's total budget; at it, the run finishes with what it has (admin)",
    responses=responses(401, 403, 404, 409, 422, 503),
)
def patch_budget(run_id: RunId, body: BudgetIn, user: AdminUser, db: DatabaseDep) -> RunOut:
    with db.session() as session:
        return run_out(set_budget(session, run_id, body.budget))


@router.get(
    "/runs/{run_id}/rounds",
    response_model=RunProgressOut,
    summary="The run's DAgger rounds so far: tier, loss, cost, moves up the hierarchy (admin)",
    responses=responses(401, 403, 404, 422, 503),
)
def get_rounds(run_id: RunId, user: AdminUser, db: DatabaseDep) -> RunProgressOut:
    with db.session(write=False) as session:
        run = get_run(session, run_id)
        loop = get_run_loop(session, run_id)
        state = loop.dagger_state if loop is not None else {}
        plan = loop.plan if loop is not None else None
        return RunProgressOut(
            run_id=run.id,
            status=run.status,
            finished=bool(loop is not None and loop.finished),
            stopped=state.get("stopped"),
            round_in_flight=None
            if plan is None
            else {"tier": plan["tier"], "round": plan["round"], "demos": len(plan["rollouts"])},
            rounds=[RoundOut(**r) for r in state.get("history", [])],
        )


@router.get(
    "/jobs",
    response_model=list[JobOut],
    summary="The worker's jobs, newest first; ?status=dead lists those out of attempts (admin)",
    responses=responses(401, 403, 422, 503),
)
def get_jobs(
    user: AdminUser,
    db: DatabaseDep,
    run_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    status: JobStatusName | None = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 200,
) -> list[JobOut]:
    with db.session(write=False) as session:
        return [
            JobOut.model_validate(job, from_attributes=True)
            for job in list_jobs(session, run_id=run_id, status=status, limit=limit)
        ]
