"""frame routes: a per-state run's decision for each frame (gated out, routed, audited)

Revision ID: x001
Revises: ka04
Create Date: 2026-12-24 02:00:00

One row per frame of a per-state run's roll-out (backend/db/frame_routes.py): the tier that
labels it (NULL: the gate left it unlabelled), where the router sent it, whether every tier
labels it, and the signals the decision rested on.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "x001"
down_revision: str | None = "ka04"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "frame_routes",
        sa.Column("frame_id", sa.Integer(), nullable=False),
        sa.Column("rollout_id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("chosen", sa.String(length=16), nullable=True),
        sa.Column("routed", sa.String(length=16), nullable=True),
        sa.Column("audited", sa.Boolean(), nullable=False),
        sa.Column("confidence", sa.Float(), nullable=False),
        sa.Column("spread", sa.Float(), nullable=True),
        sa.Column("risk", sa.Float(), nullable=True),
        sa.Column("p_differ", sa.JSON(), nullable=True),
        sa.Column("said_differ", sa.JSON(), nullable=True),
        sa.ForeignKeyConstraint(
            ["frame_id"], ["frames.id"], name=op.f("fk_frame_routes_frame_id_frames")
        ),
        sa.ForeignKeyConstraint(
            ["rollout_id"], ["rollouts.id"], name=op.f("fk_frame_routes_rollout_id_rollouts")
        ),
        sa.ForeignKeyConstraint(["run_id"], ["runs.id"], name=op.f("fk_frame_routes_run_id_runs")),
        sa.PrimaryKeyConstraint("frame_id", name=op.f("pk_frame_routes")),
    )
    op.create_index("ix_frame_routes_run_id", "frame_routes", ["run_id"])
    op.create_index(op.f("ix_frame_routes_rollout_id"), "frame_routes", ["rollout_id"])


def downgrade() -> None:
    op.drop_index(op.f("ix_frame_routes_rollout_id"), table_name="frame_routes")
    op.drop_index("ix_frame_routes_run_id", table_name="frame_routes")
    op.drop_table("frame_routes")
