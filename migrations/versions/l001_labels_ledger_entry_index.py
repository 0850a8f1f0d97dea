"""labels: an index on ledger_entry_id (a label's charge; the LeRobot export pages by it)

Revision ID: l001
Revises: f001
Create Date: 2026-12-17 17:45:00

backend/db/lerobot.py reads labels in ledger-entry order (WHERE ledger_entry_id > ? ORDER BY
ledger_entry_id), and the marketplaces' payment files join labels to their charges.
"""

from collections.abc import Sequence

from alembic import op

revision: str = "l001"
down_revision: str | None = "f001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_index("ix_labels_ledger_entry_id", "labels", ["ledger_entry_id"])


def downgrade() -> None:
    op.drop_index("ix_labels_ledger_entry_id", table_name="labels")
