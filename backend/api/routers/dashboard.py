"""The admin dashboard's JSON and plots (admins only).

- GET /api/v1/admin/overview: every run with status, tier, round, cost and best score; cost and
  labels by tier; labels, earnings and quality per person; the plots' URLs. The page polls it.
- GET /api/v1/admin/runs/{run_id}/score-vs-cost.svg, .../cost-over-time.svg: one run's plots;
  with the setting LADDER_REFERENCE_RESULTS, the score plot also draws the offline curves of a
  committed results.json (backend/api/reference.py).
- GET /api/v1/admin/cost-over-time.svg, /api/v1/admin/labels.svg: all runs together.

Every figure is derived from the cost ledger and the evaluations (never a kept counter). Plot URLs
carry a version (`?v=`) that changes exactly when their data does, so the page swaps an image only
when there is something new, and the SVGs can be cached per version.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from datetime import datetime
from typing import Annotated

from cachetools import LRUCache
from fastapi import APIRouter, Depends, Path, Request
from fastapi.responses import Response
from pydantic import BaseModel, Field
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.api import plots, reference
from backend.api.deps import AdminUser, DatabaseDep, SettingsDep
from backend.api.schemas import ErrorOut
from backend.db import known_answers as ka
from backend.db.base import utcnow
from backend.db.models import CostEntry, Evaluation, KnownAnswerResponse, Person, Run
from backend.db.runs import get_run
from backend.supervisors.tiers import SIMULATED_TIERS, TIERS

router = APIRouter(prefix="/admin", tags=["admin"])

_ERRORS = {401: {"model": ErrorOut}, 403: {"model": ErrorOut}}
SVG_HEADERS = {
    # The SVG is an image: nothing in it may run or load, whatever a name inside it says.
    "Content-Security-Policy": "default-src 'none'; style-src 'unsafe-inline'",
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "private, max-age=3600",
}


class TierRow(BaseModel):
    tier: str
    simulated: bool
    labels: int
    demos: int
    cost: float


class TierSettingRow(BaseModel):
    tier: str
    simulated: bool
    demos: int


class RunRow(BaseModel):
    id: int
    name: str
    status: str
    current_tier: str | None
    current_tier_simulated: bool
    round: int
    strategy: str
    tiers: list[TierSettingRow]
    cost: float
    labels: int
    evaluations: int
    best_score: float | None = Field(description="best test-set score so far, 0-2")
    latest_score: float | None
    score_plot_url: str
    cost_plot_url: str


class PersonRow(BaseModel):
    username: str
    role: str
    labels: int
    demos: int
    earned: float
    known_answers: int = Field(description="known-answer frames answered inside real work")
    agreed: int
    quality: float | None = Field(description="agreed / known_answers; null before any")
    practice_answered: int
    practice_agreed: int


class Totals(BaseModel):
    cost: float
    labels: int
    demos: int
    runs: int


class PlotUrls(BaseModel):
    cost_over_time: str
    labels_by_tier: str


class Overview(BaseModel):
    generated_at: datetime
    version: str = Field(description="changes whenever any figure on the dashboard changes")
    totals: Totals
    by_tier: list[TierRow]
    runs: list[RunRow]
    people: list[PersonRow]
    plots: PlotUrls


def _dashboard_runs(session: Session) -> list[Run]:
    """Every run."""
    return list(session.scalars(select(Run).order_by(Run.id)))


def _version(session: Session, run_id: int | None = None) -> str:
    """A stamp of the ledger and the evaluations (append-only, so count + max id is exact)."""
    ledger = select(func.count(CostEntry.id), func.max(CostEntry.id))
    evals = select(func.count(Evaluation.id), func.max(Evaluation.id))
    if run_id is not None:
        ledger = ledger.where(CostEntry.run_id == run_id)
        evals = evals.where(Evaluation.run_id == run_id)
    n, m = session.execute(ledger).one()
    e, f = session.execute(evals).one()
    return f"{n}.{m or 0}.{e}.{f or 0}"


def build_overview(session: Session) -> Overview:
    runs = _dashboard_runs(session)
    run_ids = [r.id for r in runs]
    per_run = {
        run_id: (float(cost or 0.0), int(labels or 0))
        for run_id, cost, labels in session.execute(
            select(
                CostEntry.run_id, func.sum(CostEntry.amount), func.sum(CostEntry.labels)
            ).group_by(CostEntry.run_id)
        )
    }
    scores: dict[int, list[float]] = {}
    for run_id, score in session.execute(
        select(Evaluation.run_id, Evaluation.score).order_by(
            Evaluation.run_id, Evaluation.policy_version
        )
    ):
        scores.setdefault(run_id, []).append(float(score))
    tier_rows = {
        tier: (int(labels or 0), int(demos or 0), float(cost or 0.0))
        for tier, labels, demos, cost in session.execute(
            select(
                CostEntry.tier,
                func.sum(CostEntry.labels),
                func.sum(CostEntry.demos),
                func.sum(CostEntry.amount),
            )
            .where(CostEntry.run_id.in_(run_ids))
            .group_by(CostEntry.tier)
        )
    }
    by_tier = [
        TierRow(tier=t, simulated=t in SIMULATED_TIERS, labels=v[0], demos=v[1], cost=v[2])
        for t in TIERS
        if (v := tier_rows.get(t))
    ]
    versions = {r.id: _version(session, r.id) for r in runs}
    run_rows = [
        RunRow(
            id=r.id,
            name=r.name,
            status=r.status,
            current_tier=r.current_tier,
            current_tier_simulated=r.current_tier in SIMULATED_TIERS,
            round=r.round,
            strategy=r.strategy,
            tiers=[
                TierSettingRow(
                    tier=t["tier"], simulated=t["tier"] in SIMULATED_TIERS, demos=int(t["demos"])
                )
                for t in r.tiers
            ],
            cost=per_run.get(r.id, (0.0, 0))[0],
            labels=per_run.get(r.id, (0.0, 0))[1],
            evaluations=len(scores.get(r.id, [])),
            best_score=max(scores[r.id]) if scores.get(r.id) else None,
            latest_score=scores[r.id][-1] if scores.get(r.id) else None,
            score_plot_url=f"/api/v1/admin/runs/{r.id}/score-vs-cost.svg?v={versions[r.id]}",
            cost_plot_url=f"/api/v1/admin/runs/{r.id}/cost-over-time.svg?v={versions[r.id]}",
        )
        for r in runs
    ]
    earned: dict[int, tuple[int, int, float]] = {
        pid: (int(n or 0), int(d or 0), float(a or 0.0))
        for pid, n, d, a in session.execute(
            select(
                CostEntry.person_id,
                func.sum(CostEntry.labels),
                func.sum(CostEntry.demos),
                func.sum(CostEntry.amount),
            )
            .where(CostEntry.person_id.is_not(None))
            .group_by(CostEntry.person_id)
        )
    }
    quality = ka.quality_scores(session)
    people = []
    for p in session.scalars(select(Person).order_by(Person.username)):
        n, d, a = earned.get(p.id, (0, 0, 0.0))
        q = quality.get(p.username)
        people.append(
            PersonRow(
                username=p.username,
                role=p.role,
                labels=n,
                demos=d,
                earned=a,
                known_answers=q.answered if q else 0,
                agreed=q.agreed if q else 0,
                quality=q.quality if q else None,
                practice_answered=q.practice_answered if q else 0,
                practice_agreed=q.practice_agreed if q else 0,
            )
        )
    # Quality answers change the people table but not the ledger: include them in the stamp.
    answered = session.scalar(
        select(func.count(KnownAnswerResponse.id)).where(KnownAnswerResponse.control.is_not(None))
    )
    version = f"{_version(session)}.{answered}.{len(runs)}"
    totals = Totals(
        cost=sum(r.cost for r in by_tier),
        labels=sum(r.labels for r in by_tier),
        demos=sum(r.demos for r in by_tier),
        runs=len(runs),
    )
    return Overview(
        generated_at=utcnow(),
        version=version,
        totals=totals,
        by_tier=by_tier,
        runs=run_rows,
        people=people,
        plots=PlotUrls(
            cost_over_time=f"/api/v1/admin/cost-over-time.svg?v={_version(session)}",
            labels_by_tier=f"/api/v1/admin/labels.svg?v={_version(session)}",
        ),
    )


@router.get(
    "/overview",
    response_model=Overview,
    summary="Everything the dashboard shows",
    responses=_ERRORS,
)
def overview(user: AdminUser, db: DatabaseDep) -> Overview:
    with db.session(write=False) as session:
        return build_overview(session)


class SvgCache:
    """A few recent plots by (kind, id, data version): polling never redraws unchanged data."""

    def __init__(self, size: int = 64):
        self._items: LRUCache[tuple, bytes] = LRUCache(maxsize=size)
        self._lock = threading.Lock()  # cachetools' caches are not thread-safe

    def get(self, key: tuple, draw: Callable[[], bytes]) -> bytes:
        with self._lock:
            svg = self._items.get(key)
        if svg is None:
            svg = draw()  # outside the lock: two requests may draw the same plot once each
            with self._lock:
                self._items[key] = svg
        return svg


async def svg_cache(request: Request) -> SvgCache:
    """This app's plot cache (per app: ids and versions belong to its database)."""
    return request.app.state.svg_cache


SvgCacheDep = Annotated[SvgCache, Depends(svg_cache)]


def _svg_response(svg: bytes) -> Response:
    return Response(svg, media_type="image/svg+xml", headers=SVG_HEADERS)


_SVG_DOC = {200: {"content": {"image/svg+xml": {}}, "description": "an SVG image"}}


def _charges(session: Session, run_ids: list[int]) -> list[plots.Charge]:
    rows = session.execute(
        select(CostEntry.created_at, CostEntry.tier, CostEntry.amount)
        .where(CostEntry.run_id.in_(run_ids))
        .order_by(CostEntry.id)
    )
    return [plots.Charge(at, tier, float(amount)) for at, tier, amount in rows]


@router.get(
    "/runs/{run_id}/score-vs-cost.svg",
    response_class=Response,
    summary="Score against cumulative cost for one run (SVG)",
    responses={**_SVG_DOC, **_ERRORS, 404: {"model": ErrorOut}},
)
def score_vs_cost(
    user: AdminUser,
    db: DatabaseDep,
    cache: SvgCacheDep,
    settings: SettingsDep,
    run_id: int = Path(ge=1, le=2**31 - 1),
) -> Response:
    offline = reference.load(settings.reference_results)
    with db.session(write=False) as session:
        run = get_run(session, run_id)
        curves, note = (
            reference.curves_for(offline, [t["tier"] for t in run.tiers], run.strategy)
            if offline is not None
            else ([], "")
        )
        key = (
            "score",
            run_id,
            _version(session, run_id),
            run.name,
            offline.stamp if offline else None,
        )
        points = [
            plots.ScorePoint(
                e.policy_version, e.tier, e.round, float(e.cumulative_cost), float(e.score)
            )
            for e in session.scalars(
                select(Evaluation)
                .where(Evaluation.run_id == run_id)
                .order_by(Evaluation.policy_version)
            )
        ]
        title = f"{run.name}: score against cost"
    return _svg_response(
        cache.get(key, lambda: plots.score_vs_cost_svg(title, points, curves, note))
    )


@router.get(
    "/runs/{run_id}/cost-over-time.svg",
    response_class=Response,
    summary="Cumulative cost over time for one run, by tier (SVG)",
    responses={**_SVG_DOC, **_ERRORS, 404: {"model": ErrorOut}},
)
def run_cost_over_time(
    user: AdminUser,
    db: DatabaseDep,
    cache: SvgCacheDep,
    run_id: int = Path(ge=1, le=2**31 - 1),
) -> Response:
    with db.session(write=False) as session:
        run = get_run(session, run_id)
        key = ("run-cost", run_id, _version(session, run_id), run.name)
        charges = _charges(session, [run_id])
        title = f"{run.name}: cumulative cost"
    return _svg_response(cache.get(key, lambda: plots.cost_over_time_svg(title, charges)))


@router.get(
    "/cost-over-time.svg",
    response_class=Response,
    summary="Cumulative cost over time of all runs, by tier (SVG)",
    responses={**_SVG_DOC, **_ERRORS},
)
def cost_over_time(user: AdminUser, db: DatabaseDep, cache: SvgCacheDep) -> Response:
    with db.session(write=False) as session:
        run_ids = [r.id for r in _dashboard_runs(session)]
        key = ("cost", _version(session), tuple(run_ids))
        charges = _charges(session, run_ids)
    return _svg_response(
        cache.get(key, lambda: plots.cost_over_time_svg("All runs: cumulative cost", charges))
    )


@router.get(
    "/labels.svg",
    response_class=Response,
    summary="Labels per tier and per person (SVG)",
    responses={**_SVG_DOC, **_ERRORS},
)
def labels_plot(user: AdminUser, db: DatabaseDep, cache: SvgCacheDep) -> Response:
    with db.session(write=False) as session:
        run_ids = [r.id for r in _dashboard_runs(session)]
        key = ("labels", _version(session), tuple(run_ids))
        by_tier = {
            tier: int(n or 0)
            for tier, n in session.execute(
                select(CostEntry.tier, func.sum(CostEntry.labels))
                .where(CostEntry.run_id.in_(run_ids))
                .group_by(CostEntry.tier)
            )
        }
        by_person = [
            (username, tier, int(n or 0))
            for username, tier, n in session.execute(
                select(Person.username, CostEntry.tier, func.sum(CostEntry.labels))
                .join(Person, Person.id == CostEntry.person_id)
                .where(CostEntry.run_id.in_(run_ids))
                .group_by(Person.username, CostEntry.tier)
                .order_by(Person.username)
            )
        ]
    return _svg_response(cache.get(key, lambda: plots.labels_svg(by_tier, by_person)))
