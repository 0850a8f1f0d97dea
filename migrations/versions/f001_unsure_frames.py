"""unsure frames: frames a person marked "I can't tell" in a submission (never labels)

Revision ID: f001
Revises: r001
Create Date: 2026-12-17 15:00:00

Table of backend/db/unsure.py. Such a frame is in the submission's body like every frame, but is
recorded here instead of in labels: no dataset, no training, no charge.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "f001"
down_revision: str | None = "r001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "unsure_frames",
        sa.Column("assignment_id", sa.String(length=36), nullable=False),
        sa.Column("frame_id", sa.Integer(), nullable=False),
        sa.Column("person_id", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["assignment_id"],
            ["assignments.id"],
            name=op.f("fk_unsure_frames_assignment_id_assignments"),
        ),
        sa.ForeignKeyConstraint(
            ["frame_id"], ["frames.id"], name=op.f("fk_unsure_frames_frame_id_frames")
        ),
        sa.ForeignKeyConstraint(
            ["person_id"], ["people.id"], name=op.f("fk_unsure_frames_person_id_people")
        ),
        sa.PrimaryKeyConstraint("assignment_id", "frame_id", name=op.f("pk_unsure_frames")),
    )
    op.create_index("ix_unsure_frames_person_id", "unsure_frames", ["person_id"])


def downgrade() -> None:
    op.drop_index("ix_unsure_frames_person_id", table_name="unsure_frames")
    op.drop_table("unsure_frames")
