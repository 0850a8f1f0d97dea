"""Frames a person could not judge ("I can't tell"): recorded per assignment, never labels.

A submission may flag a frame `unsure` (API: `LabelIn.unsure`). The frame is still one of the
assignment's frames (every frame is in the body exactly once, with a valid control), but its
control is not stored as a label: so it is in no dataset and no training set, and it is not
charged (the submission's ledger entry counts and prices only the labels stored). A row here
says who could not tell on which frame of which assignment: for the person's own history, and
for whoever wants to know which frames are hard to judge. Rows are written once, with the
submission, in its transaction.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from datetime import datetime

from sqlalchemy import Connection, func, select
from sqlalchemy.orm import Session

from backend.db.base import UTCDateTime
from backend.db.models import UnsureFrame
from backend.db.session import connection_of, statement

_INSERT_UNSURE = statement(
    "INSERT INTO unsure_frames (assignment_id, frame_id, person_id, created_at)"
    " VALUES (:assignment_id, :frame_id, :person_id, :created_at)",
    created_at=UTCDateTime(),
)


def record_unsure(
    session: Session | Connection,
    assignment_id: str,
    person_id: int,
    frame_ids: Collection[int],
    now: datetime,
) -> None:
    """One row per frame the person could not tell (in the submission's transaction)."""
    if not frame_ids:
        return
    rows = [
        {
            "assignment_id": assignment_id,
            "frame_id": int(f),
            "person_id": person_id,
            "created_at": now,
        }
        for f in sorted(frame_ids)
    ]
    connection_of(session).execute(_INSERT_UNSURE, rows)


def unsure_counts(session: Session, assignment_ids: Sequence[str]) -> dict[str, int]:
    """assignment id -> frames marked "I can't tell" in its submission (absent: none)."""
    if not assignment_ids:
        return {}
    rows = session.execute(
        select(UnsureFrame.assignment_id, func.count())
        .where(UnsureFrame.assignment_id.in_(list(assignment_ids)))
        .group_by(UnsureFrame.assignment_id)
    )
    return {a: int(n) for a, n in rows}
