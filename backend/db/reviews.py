"""Reviews of labels: an admin approves or rejects a label after looking at it over its frame.

A rejected label stays where it is (labels and the cost ledger are append-only), but it is left
out of every dataset export and of the training data from then on; its charge stays in the ledger
and is reported as rejected cost beside the total. One row per reviewed label: a later review of
the same label changes its decision (an admin may correct a mistake), and who decided when is kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import (
    Select,
    exists,
    func,
    select,
)
from sqlalchemy.orm import Session

from backend.db.errors import NotFound
from backend.db.models import Frame, Label, LabelReview, Person

DECISIONS: tuple[str, ...] = ("approved", "rejected")


def not_rejected(query: Select) -> Select:
    """`query` (over Label) without rejected labels: the filter datasets and training share."""
    rejected = exists().where(LabelReview.label_id == Label.id, LabelReview.decision == "rejected")
    return query.where(~rejected)


def review_label(session: Session, label_id: int, decision: str, reviewer_id: int) -> LabelReview:
    """Record (or change) the decision on one label. ValueError for an unknown decision,
    NotFound for an unknown label."""
    if decision not in DECISIONS:
        raise ValueError(f"decision must be one of {', '.join(DECISIONS)}, got {decision!r}")
    if session.get(Label, label_id) is None:
        raise NotFound(f"no label {label_id}")
    review = session.scalars(select(LabelReview).where(LabelReview.label_id == label_id)).first()
    if review is None:
        review = LabelReview(label_id=label_id, decision=decision, reviewer_id=reviewer_id)
        session.add(review)
    else:
        review.decision, review.reviewer_id = decision, reviewer_id
    session.flush()
    return review


def rejected_label_keys(session: Session, run_id: int) -> set[tuple[int, int, str]]:
    """(roll-out id, t, tier) of every rejected label of a run: what training leaves out."""
    rows = session.execute(
        select(Label.rollout_id, Frame.t, Label.tier)
        .join(Frame, Frame.id == Label.frame_id)
        .join(LabelReview, LabelReview.label_id == Label.id)
        .where(Label.run_id == run_id, LabelReview.decision == "rejected")
    )
    return {(int(r), int(t), str(tier)) for r, t, tier in rows}


@dataclass(frozen=True)
class ReviewItem:
    label_id: int
    run_id: int
    rollout_id: int
    frame_id: int
    t: int
    tier: str
    labeller: str
    control: list[float]
    policy_control: list[float]
    state: list[float]
    cost: float
    created_at: datetime
    decision: str | None  # None: not reviewed yet


def review_items(
    session: Session,
    *,
    run_id: int | None = None,
    labeller: str | None = None,
    decision: str | None = None,
    human_only: bool = True,
    before_id: int | None = None,
    limit: int = 20,
) -> list[ReviewItem]:
    """Labels to review, newest first. `decision` is 'approved', 'rejected' or 'unreviewed'."""
    query = (
        select(
            Label.id,
            Label.run_id,
            Label.rollout_id,
            Label.frame_id,
            Frame.t,
            Label.tier,
            Person.username,
            Label.control,
            Frame.policy_control,
            Frame.state,
            Label.cost,
            Label.created_at,
            LabelReview.decision,
        )
        .join(Frame, Frame.id == Label.frame_id)
        .outerjoin(Person, Person.id == Label.person_id)
        .outerjoin(LabelReview, LabelReview.label_id == Label.id)
        .order_by(Label.id.desc())
        .limit(limit)
    )
    if run_id is not None:
        query = query.where(Label.run_id == run_id)
    if labeller:
        query = query.where(func.lower(Person.username) == labeller.lower())
    if human_only:
        query = query.where(Label.person_id.is_not(None))
    if before_id is not None:
        query = query.where(Label.id < before_id)
    if decision == "unreviewed":
        query = query.where(LabelReview.id.is_(None))
    elif decision is not None:
        query = query.where(LabelReview.decision == decision)
    return [
        ReviewItem(
            label_id=r[0],
            run_id=r[1],
            rollout_id=r[2],
            frame_id=r[3],
            t=r[4],
            tier=r[5],
            labeller=r[6] if r[6] is not None else r[5],
            control=list(r[7]),
            policy_control=list(r[8]),
            state=list(r[9]),
            cost=float(r[10]),
            created_at=r[11],
            decision=r[12],
        )
        for r in session.execute(query)
    ]


@dataclass(frozen=True)
class RejectedCost:
    labels: int
    cost: float


def rejected_costs(session: Session, run_id: int | None = None) -> dict[str, RejectedCost]:
    """Cost of rejected labels per tier (still in the ledger, marked here), one run or all."""
    query = (
        select(Label.tier, func.count(), func.coalesce(func.sum(Label.cost), 0.0))
        .join(LabelReview, LabelReview.label_id == Label.id)
        .where(LabelReview.decision == "rejected")
        .group_by(Label.tier)
    )
    if run_id is not None:
        query = query.where(Label.run_id == run_id)
    return {tier: RejectedCost(int(n), float(c)) for tier, n, c in session.execute(query)}


def rejected_by_person(session: Session) -> dict[tuple[str, str], RejectedCost]:
    """Cost of rejected labels per (username, tier), for the earnings export."""
    rows = session.execute(
        select(Person.username, Label.tier, func.count(), func.sum(Label.cost))
        .join(Person, Person.id == Label.person_id)
        .join(LabelReview, LabelReview.label_id == Label.id)
        .where(LabelReview.decision == "rejected")
        .group_by(Person.username, Label.tier)
    )
    return {(u, t): RejectedCost(int(n), float(c or 0.0)) for u, t, n, c in rows}
