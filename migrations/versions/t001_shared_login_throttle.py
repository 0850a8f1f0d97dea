"""login throttle: failed sign-ins counted in the database, shared by every server process

Revision ID: t001
Revises: ka02
Create Date: 2026-12-17 12:00:00

login_failures (backend/db/throttle.py): per client IP and per username at an IP, the failures
in the current window and the time the key is locked out until (Unix seconds).
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "t001"
down_revision: str | None = "ka02"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "login_failures",
        sa.Column("throttle_key", sa.String(length=200), nullable=False),
        sa.Column("failures", sa.Integer(), nullable=False),
        sa.Column("window_started", sa.Float(), nullable=False),
        sa.Column("locked_until", sa.Float(), nullable=False),
        sa.PrimaryKeyConstraint("throttle_key", name=op.f("pk_login_failures")),
    )


def downgrade() -> None:
    op.drop_table("login_failures")
