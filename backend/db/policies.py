"""Policy versions (the weights after each round, as state-dict files) and their evaluations."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.db.errors import Conflict, NotFound
from backend.db.frames import BlobStore
from backend.db.ledger import total_cost
from backend.db.models import Evaluation, PolicyVersion
from backend.db.runs import get_run
from backend.sim.outcome import Outcome
from backend.supervisors.tiers import validate_tier


def policy_store(policies_dir: Path | str) -> BlobStore:
    """State-dict files under LADDER_DATA_DIR/policies/, content-addressed."""
    return BlobStore(policies_dir, suffix=".pt")


def add_policy_version(
    session: Session,
    run_id: int,
    tier: str,
    round: int,
    weights: bytes | Path,
    store: BlobStore,
    *,
    version: int | None = None,
    metrics: dict[str, Any] | None = None,
) -> PolicyVersion:
    """Record a policy version: the state-dict file (bytes of `torch.save(state_dict)`, or a path
    to such a file) goes into the store. `version` defaults to the run's last version + 1 (first 1).
    """
    run = get_run(session, run_id)
    run.tier_settings(validate_tier(tier))
    data = Path(weights).read_bytes() if isinstance(weights, Path) else bytes(weights)
    if not data:
        raise ValueError("a policy's state-dict file is empty")
    if version is None:
        last = session.scalar(
            select(func.max(PolicyVersion.version)).where(PolicyVersion.run_id == run_id)
        )
        version = (last or 0) + 1
    elif session.scalars(
        select(PolicyVersion).where(
            PolicyVersion.run_id == run_id, PolicyVersion.version == version
        )
    ).first():
        raise Conflict(f"run {run_id} already has policy version {version}")
    policy = PolicyVersion(
        run_id=run_id,
        version=version,
        tier=tier,
        round=round,
        blob_key=store.put(data),
        size_bytes=len(data),
        metrics=dict(metrics or {}),
    )
    session.add(policy)
    session.flush()
    return policy


def get_policy_version(session: Session, run_id: int, version: int) -> PolicyVersion:
    policy = session.scalars(
        select(PolicyVersion).where(
            PolicyVersion.run_id == run_id, PolicyVersion.version == version
        )
    ).first()
    if policy is None:
        raise NotFound(f"run {run_id} has no policy version {version}")
    return policy


def latest_policy_version(session: Session, run_id: int) -> PolicyVersion | None:
    return session.scalars(
        select(PolicyVersion)
        .where(PolicyVersion.run_id == run_id)
        .order_by(PolicyVersion.version.desc())
        .limit(1)
    ).first()


def add_evaluation(
    session: Session,
    run_id: int,
    policy_version: int,
    outcomes: Sequence[int],
    *,
    cumulative_cost: float | None = None,
) -> Evaluation:
    """A policy version's test-set result: per-configuration outcomes (0/1/2); score = mean.

    cumulative_cost defaults to the run's ledger total now (what was spent to get this policy).
    """
    policy = get_policy_version(session, run_id, policy_version)
    outcomes = [int(o) for o in outcomes]
    if not outcomes:
        raise ValueError("an evaluation needs at least one outcome")
    bad = [o for o in outcomes if o not in tuple(Outcome)]
    if bad:
        raise ValueError(f"outcomes are 0, 1 or 2; got {bad[:5]}")
    if session.scalars(
        select(Evaluation).where(
            Evaluation.run_id == run_id, Evaluation.policy_version == policy_version
        )
    ).first():
        raise Conflict(f"policy version {policy_version} of run {run_id} is already evaluated")
    evaluation = Evaluation(
        run_id=run_id,
        policy_version_id=policy.id,
        policy_version=policy_version,
        tier=policy.tier,
        round=policy.round,
        cumulative_cost=total_cost(session, run_id) if cumulative_cost is None else cumulative_cost,
        score=sum(outcomes) / len(outcomes),
        outcomes=outcomes,
    )
    session.add(evaluation)
    session.flush()
    return evaluation


def scores_for_run(session: Session, run_id: int) -> list[Evaluation]:
    """The run's evaluations in policy-version order (score versus cumulative cost)."""
    get_run(session, run_id)
    return list(
        session.scalars(
            select(Evaluation)
            .where(Evaluation.run_id == run_id)
            .order_by(Evaluation.policy_version)
        )
    )
