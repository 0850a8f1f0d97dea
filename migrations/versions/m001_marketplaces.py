"""marketplaces: MTurk and Prolific workers as crowd people, their sessions, per-run settings

Revision ID: m001
Revises: l001
Create Date: 2026-12-17 17:45:00

Tables of backend/db/marketplaces.py: one account per (marketplace, worker id); one session per
MTurk assignment or Prolific session of one worker, bound to the Ladder assignment it labels;
a run's own Prolific completion code.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "m001"
down_revision: str | None = "l001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "marketplace_run_settings",
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("prolific_completion_code", sa.String(length=64), nullable=True),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["run_id"], ["runs.id"], name=op.f("fk_marketplace_run_settings_run_id_runs")
        ),
        sa.PrimaryKeyConstraint("run_id", name=op.f("pk_marketplace_run_settings")),
    )
    op.create_table(
        "marketplace_workers",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("marketplace", sa.String(length=16), nullable=False),
        sa.Column("worker_id", sa.String(length=64), nullable=False),
        sa.Column("person_id", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint(
            "marketplace IN ('mturk', 'prolific')", name=op.f("ck_marketplace_workers_marketplace")
        ),
        sa.ForeignKeyConstraint(
            ["person_id"], ["people.id"], name=op.f("fk_marketplace_workers_person_id_people")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_marketplace_workers")),
        sa.UniqueConstraint(
            "marketplace", "worker_id", name=op.f("uq_marketplace_workers_marketplace_worker_id")
        ),
        sa.UniqueConstraint("person_id", name=op.f("uq_marketplace_workers_person_id")),
    )
    op.create_table(
        "marketplace_sessions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("marketplace", sa.String(length=16), nullable=False),
        sa.Column("external_id", sa.String(length=64), nullable=False),
        sa.Column("study_id", sa.String(length=64), nullable=False),
        sa.Column("person_id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("assignment_id", sa.String(length=36), nullable=True),
        sa.Column("submit_to", sa.String(length=200), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("completed_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint(
            "marketplace IN ('mturk', 'prolific')", name=op.f("ck_marketplace_sessions_marketplace")
        ),
        sa.ForeignKeyConstraint(
            ["assignment_id"],
            ["assignments.id"],
            name=op.f("fk_marketplace_sessions_assignment_id_assignments"),
        ),
        sa.ForeignKeyConstraint(
            ["person_id"], ["people.id"], name=op.f("fk_marketplace_sessions_person_id_people")
        ),
        sa.ForeignKeyConstraint(
            ["run_id"], ["runs.id"], name=op.f("fk_marketplace_sessions_run_id_runs")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_marketplace_sessions")),
        sa.UniqueConstraint("assignment_id", name=op.f("uq_marketplace_sessions_assignment_id")),
        sa.UniqueConstraint(
            "marketplace",
            "external_id",
            "person_id",
            name=op.f("uq_marketplace_sessions_marketplace_external_id_person_id"),
        ),
    )
    op.create_index("ix_marketplace_sessions_run_id", "marketplace_sessions", ["run_id"])


def downgrade() -> None:
    op.drop_index("ix_marketplace_sessions_run_id", table_name="marketplace_sessions")
    op.drop_table("marketplace_sessions")
    op.drop_table("marketplace_workers")
    op.drop_table("marketplace_run_settings")
