"""Runs: one hierarchical-DAgger training each, with its tier hierarchy and its state."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.db.errors import NotFound
from backend.db.models import Run, RunStatus
from backend.learning.spec import InvalidRunSpec, RunSpec
from backend.supervisors.tiers import validate_tier

# RunSpec fields with a column of their own in `runs` (API.md's run fields; `budget` changes as
# the run goes); every other setting is stored, defaults filled in, in the `options` column.
RUN_COLUMNS: tuple[str, ...] = (
    "name",
    "tiers",
    "strategy",
    "epsilon",
    "rollouts_per_round",
    "seed",
    "max_rounds_per_tier",
    "beta",
    "budget",
)


def create_run(session: Session, spec: RunSpec) -> Run:
    """A new run in status `pending`, at the first tier of its hierarchy, round 0.

    Every setting is stored as validated, defaults included, so a later change of a default
    does not change a run that exists."""
    settings = spec.model_dump(mode="json")
    run = Run(
        **{name: settings.pop(name) for name in RUN_COLUMNS},
        options=settings,
        status=RunStatus.pending,
        current_tier=spec.tiers[0].tier,
        round=0,
    )
    session.add(run)
    session.flush()
    return run


def run_spec(run: Run) -> RunSpec:
    """The run's specification as stored; InvalidRunSpec (final) if it no longer validates."""
    try:
        return RunSpec.model_validate(
            {**(run.options or {}), **{name: getattr(run, name) for name in RUN_COLUMNS}}
        )
    except ValueError as exc:
        raise InvalidRunSpec(f"run {run.id} has a bad setting: {exc}") from None


def get_run(session: Session, run_id: int) -> Run:
    run = session.get(Run, run_id)
    if run is None:
        raise NotFound(f"no run {run_id}")
    return run


def list_runs(session: Session) -> list[Run]:
    return list(session.scalars(select(Run).order_by(Run.id)))


def update_run_state(
    session: Session,
    run_id: int,
    *,
    status: str | None = None,
    current_tier: str | None = None,
    round: int | None = None,
    error: str | None = None,
) -> Run:
    """Move a run on (the worker's job): status, tier, round, and the error of a failed run."""
    run = get_run(session, run_id)
    if status is not None:
        if status not in tuple(RunStatus):
            expected = tuple(s.value for s in RunStatus)
            raise ValueError(f"unknown run status {status!r}; expected one of {expected}")
        run.status = status
    if current_tier is not None:
        run.tier_settings(validate_tier(current_tier))
        run.current_tier = current_tier
    if round is not None:
        if round < 0:
            raise ValueError(f"round must be >= 0, got {round}")
        run.round = round
    if error is not None:
        run.error = error
    session.flush()
    return run
