"""known answers: practice frames and quality frames, disjoint

Revision ID: ka02
Revises: b001
Create Date: 2026-12-17 11:50:00

known_answers.purpose: 'practice' (the tutorial's frames, whose answers are shown) or 'quality'
(frames of real roll-outs answered by the simulated expert, never shown). Every frame known
before is a practice frame: its answer has been shown, so it can measure no one.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "ka02"
down_revision: str | None = "b001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("known_answers") as batch:
        batch.add_column(
            sa.Column("purpose", sa.String(length=16), server_default="practice", nullable=False)
        )
        batch.create_check_constraint(
            op.f("ck_known_answers_purpose"), "purpose IN ('practice', 'quality')"
        )


def downgrade() -> None:
    op.execute(
        "DELETE FROM known_answer_responses WHERE known_answer_id IN"
        " (SELECT id FROM known_answers WHERE purpose = 'quality')"
    )
    op.execute("DELETE FROM known_answers WHERE purpose = 'quality'")
    with op.batch_alter_table("known_answers") as batch:
        batch.drop_constraint(op.f("ck_known_answers_purpose"), type_="check")
        batch.drop_column("purpose")
