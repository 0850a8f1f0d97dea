"""Runs: create and list them, their costs from the ledger, their scores from the evaluations."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from backend.api.deps import AdminUser, CurrentUser, DatabaseDep
from backend.api.errors import responses
from backend.api.schemas import MAX_ID, CostsOut, RunCreate, RunOut, ScoreOut, TierCostOut
from backend.db.ledger import costs_for_run
from backend.db.models import Run
from backend.db.policies import scores_for_run
from backend.db.runs import create_run, get_run, list_runs

router = APIRouter(tags=["runs"])

RunId = Annotated[int, Path(ge=1, le=MAX_ID, description="a run's id")]


def run_out(run: Run) -> RunOut:
    return RunOut.model_validate(run, from_attributes=True)


@router.post(
    "/runs",
    status_code=201,
    response_model=RunOut,
    summary="Create a run (admin)",
    responses=responses(401, 403, 413, 422, 503),
)
def post_run(body: RunCreate, user: AdminUser, db: DatabaseDep) -> RunOut:
    with db.session() as session:
        return run_out(create_run(session, body))


@router.get(
    "/runs",
    response_model=list[RunOut],
    summary="Every run",
    responses=responses(401, 503),
)
def get_runs(user: CurrentUser, db: DatabaseDep) -> list[RunOut]:
    with db.session(write=False) as session:
        return [run_out(r) for r in list_runs(session)]


@router.get(
    "/runs/{run_id}",
    response_model=RunOut,
    summary="One run: hierarchy, strategy, settings, status, current tier and round",
    responses=responses(401, 404, 422, 503),
)
def get_one_run(run_id: RunId, user: CurrentUser, db: DatabaseDep) -> RunOut:
    with db.session(write=False) as session:
        return run_out(get_run(session, run_id))


@router.get(
    "/runs/{run_id}/costs",
    response_model=CostsOut,
    summary="Cost in total and per tier, derived from the cost ledger (admin)",
    responses=responses(401, 403, 404, 422, 503),
)
def get_costs(run_id: RunId, user: AdminUser, db: DatabaseDep) -> CostsOut:
    with db.session(write=False) as session:
        costs = costs_for_run(session, run_id)
    return CostsOut(
        total=costs.total,
        by_tier={
            t: TierCostOut(labels=c.labels, demos=c.demos, cost=c.cost)
            for t, c in costs.by_tier.items()
        },
    )


@router.get(
    "/runs/{run_id}/scores",
    response_model=list[ScoreOut],
    summary="One score per evaluated policy version, in order (admin)",
    responses=responses(401, 403, 404, 422, 503),
)
def get_scores(run_id: RunId, user: AdminUser, db: DatabaseDep) -> list[ScoreOut]:
    with db.session(write=False) as session:
        return [
            ScoreOut(
                policy_version=e.policy_version,
                tier=e.tier,
                round=e.round,
                cumulative_cost=e.cumulative_cost,
                score=e.score,
                score_fraction=e.score / 2,
                outcomes=list(e.outcomes),
                created_at=e.created_at,
            )
            for e in scores_for_run(session, run_id)
        ]
