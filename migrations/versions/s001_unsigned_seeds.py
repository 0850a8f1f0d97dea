"""seeds: one unsigned 32-bit range, held unchanged in 64-bit columns

Revision ID: s001
Revises: w001
Create Date: 2026-12-17 08:30:00

runs.seed and rollouts.seed become BIGINT on PostgreSQL (SQLite's INTEGER is 64-bit already).
Roll-out seeds stored before as two's-complement signed 32-bit values are unfolded back to the
unsigned seeds they were (seed + 2**32 where negative).
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "s001"
down_revision: str | None = "w001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_COLUMNS = (("runs", False), ("rollouts", True))


def upgrade() -> None:
    if op.get_bind().dialect.name != "sqlite":
        for table, nullable in _COLUMNS:
            op.alter_column(
                table,
                "seed",
                existing_type=sa.Integer(),
                type_=sa.BigInteger(),
                existing_nullable=nullable,
            )
    op.execute("UPDATE rollouts SET seed = seed + 4294967296 WHERE seed < 0")


def downgrade() -> None:
    # Back to signed 32-bit: fold the upper half of the range as the old code stored it.
    op.execute("UPDATE rollouts SET seed = seed - 4294967296 WHERE seed >= 2147483648")
    op.execute("UPDATE runs SET seed = seed % 2147483648")
    if op.get_bind().dialect.name != "sqlite":
        for table, nullable in reversed(_COLUMNS):
            op.alter_column(
                table,
                "seed",
                existing_type=sa.BigInteger(),
                type_=sa.Integer(),
                existing_nullable=nullable,
            )
