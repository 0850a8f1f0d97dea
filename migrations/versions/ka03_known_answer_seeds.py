"""known answers: scene seeds in the unsigned 32-bit range, like every other seed

Revision ID: ka03
Revises: t001
Create Date: 2026-12-17 13:10:00

Quality frames are a roll-out's own frames, so known_answers.scene_seed holds a roll-out's seed
(unsigned 32-bit, backend/sim/seeds.py): BIGINT on PostgreSQL, as runs.seed and rollouts.seed
(s001); SQLite's INTEGER is 64-bit already.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "ka03"
down_revision: str | None = "t001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    if op.get_bind().dialect.name != "sqlite":
        op.alter_column(
            "known_answers",
            "scene_seed",
            existing_type=sa.Integer(),
            type_=sa.BigInteger(),
            existing_nullable=False,
        )


def downgrade() -> None:
    op.execute("UPDATE known_answers SET scene_seed = scene_seed % 2147483648")
    if op.get_bind().dialect.name != "sqlite":
        op.alter_column(
            "known_answers",
            "scene_seed",
            existing_type=sa.BigInteger(),
            type_=sa.Integer(),
            existing_nullable=False,
        )
