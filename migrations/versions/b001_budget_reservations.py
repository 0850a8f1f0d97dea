"""budget: assignments reserve their cost while leased

Revision ID: b001
Revises: u001
Create Date: 2026-12-17 11:40:00

assignments.reserved: the cost an active assignment of a budgeted run holds back from the run's
budget, so work is handed out only while what is left covers it (NULL: no budget, or from before).
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "b001"
down_revision: str | None = "u001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("assignments") as batch:
        batch.add_column(sa.Column("reserved", sa.Float(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("assignments") as batch:
        batch.drop_column("reserved")
