"""A per-state run's decision for each frame of its roll-outs (backend.learning.routing).

The worker routes a roll-out once it is stored (worker/per_state.py): one frame_routes row per
frame says which tier labels it (`chosen`; NULL where the gate left it unlabelled), where the
router sent it (`routed`), whether every tier of the chain labels it (`audited`: an overlap
roll-out or an audit draw), and the signals behind it. A tier is sent the frames it was chosen
for and the audited ones (SENT_TO_TIER): a programmatic tier's label job and a person's
assignment label those alone, and only their labels are bought. Written once, in the roll-out
job's transaction; read by the label and train jobs, the labelling endpoints and the run page.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import Connection, func, select
from sqlalchemy.orm import Session

from backend.db.models import Frame, FrameRoute
from backend.db.session import connection_of, statement

# Whether a frame (f, joined LEFT to its route r) is sent to :tier — every frame of a roll-out
# not routed per state is; of one routed, those chosen for the tier and the audited ones
# (FrameRoute.sent_to says the same of a loaded row).
SENT_TO_TIER = "(r.frame_id IS NULL OR r.audited OR r.chosen = :tier)"
_STEPS_SENT = statement(
    "SELECT f.t FROM frames f LEFT JOIN frame_routes r ON r.frame_id = f.id"
    f" WHERE f.rollout_id = :rollout_id AND {SENT_TO_TIER}",
    columns="t",
)


def add_frame_routes(
    session: Session, run_id: int, rollout_id: int, decisions: Sequence[dict[str, Any]]
) -> None:
    """One row per frame of the stored roll-out, from its decisions in t order (each a dict of
    FrameRoute's columns: chosen, routed, audited, confidence, spread, risk, p_differ,
    said_differ)."""
    frame_ids = list(
        session.scalars(select(Frame.id).where(Frame.rollout_id == rollout_id).order_by(Frame.t))
    )
    if len(frame_ids) != len(decisions):
        raise ValueError(
            f"roll-out {rollout_id} has {len(frame_ids)} frames, {len(decisions)} decisions"
        )
    session.add_all(
        FrameRoute(frame_id=frame_id, rollout_id=rollout_id, run_id=run_id, **decision)
        for frame_id, decision in zip(frame_ids, decisions, strict=True)
    )
    session.flush()


def routes_of(session: Session, rollout_id: int) -> list[tuple[int, FrameRoute]]:
    """(t, route) for each frame of the roll-out, in t order."""
    rows = session.execute(
        select(Frame.t, FrameRoute)
        .join(FrameRoute, FrameRoute.frame_id == Frame.id)
        .where(Frame.rollout_id == rollout_id)
        .order_by(Frame.t)
    )
    return [(t, route) for t, route in rows]


def steps_for(session: Session | Connection, rollout_id: int, tier: str) -> set[int]:
    """The steps t of the roll-out whose labels this tier is to give (SENT_TO_TIER)."""
    rows = connection_of(session).execute(_STEPS_SENT, {"rollout_id": rollout_id, "tier": tier})
    return set(rows.scalars())


def chain_of(routes: Sequence[str], top: str, tier: str) -> tuple[str, ...]:
    """The tiers a state of a round of `tier` may go to, cheapest first: the run's routes and
    its (one) tier `top`; that tier alone where the run gates without routing."""
    return (*routes, top) if routes else (tier,)


_ANSWERED = statement(
    "SELECT DISTINCT tier FROM labels WHERE rollout_id = :rollout_id UNION"
    " SELECT tier FROM label_tasks WHERE rollout_id = :rollout_id AND status = 'done'",
    columns="tier",
)


def tiers_to_ask(session: Session | Connection, rollout_id: int, chain: Sequence[str]) -> list[str]:
    """The chain's tiers that have at least one frame of the roll-out to label, cheapest first."""
    return [t for t in chain if steps_for(session, rollout_id, t)]


def labelling_complete(
    session: Session | Connection, rollout_id: int, chain: Sequence[str]
) -> bool:
    """Whether every tier sent frames of the roll-out has answered: a programmatic tier's labels
    are stored, a person's assignment is submitted (even if every frame was "I can't tell")."""
    connection = connection_of(session)
    answered = set(connection.execute(_ANSWERED, {"rollout_id": rollout_id}).scalars())
    return all(t in answered for t in tiers_to_ask(connection, rollout_id, chain))


def route_counts(session: Session, run_id: int) -> dict[str, Any] | None:
    """A per-state run's states so far: how many were visited, labelled, labelled by each tier,
    routed to each tier and audited (None: the run routes nothing)."""
    visited = session.scalar(
        select(func.count()).select_from(FrameRoute).where(FrameRoute.run_id == run_id)
    )
    if not visited:
        return None

    def by(column: Any) -> dict[str, int]:
        rows = session.execute(
            select(column, func.count())
            .where(FrameRoute.run_id == run_id, column.is_not(None))
            .group_by(column)
        ).all()
        return {str(tier): int(n) for tier, n in rows}

    labelled_by = by(FrameRoute.chosen)
    audited = session.scalar(
        select(func.count())
        .select_from(FrameRoute)
        .where(FrameRoute.run_id == run_id, FrameRoute.audited.is_(True))
    )
    return {
        "visited": int(visited),
        "labelled": sum(labelled_by.values()),
        "labelled_by": labelled_by,
        "routed_to": by(FrameRoute.routed),
        "audited": int(audited or 0),
    }
