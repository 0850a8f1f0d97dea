"""accounts: disabled flag, token revocation, usernames unique without regard to case

Revision ID: u001
Revises: s001
Create Date: 2026-12-17 11:30:00

people.disabled and people.tokens_valid_after (tokens issued before it are refused: a password
change or a disable), the revoked_tokens table (signed-out tokens by sha256), and a unique index
on lower(username). Names that already collide without regard to case keep the oldest account's
name; each later one is renamed <name>-<id> and disabled, and the rename is printed.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "u001"
down_revision: str | None = "s001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("people") as batch:
        batch.add_column(
            sa.Column("disabled", sa.Boolean(), server_default=sa.text("false"), nullable=False)
        )
        batch.add_column(
            sa.Column("tokens_valid_after", sa.Float(), server_default=sa.text("0"), nullable=False)
        )
    bind = op.get_bind()
    rows = bind.execute(sa.text("SELECT id, username FROM people ORDER BY id")).fetchall()
    seen: set[str] = set()
    for person_id, username in rows:
        key = username.lower()
        if key in seen:
            new_name = f"{username[: 64 - len(str(person_id)) - 1]}-{person_id}"
            bind.execute(
                sa.text("UPDATE people SET username = :name, disabled = :yes WHERE id = :id"),
                {"name": new_name, "yes": True, "id": person_id},
            )
            print(f"u001: account {person_id} {username!r} renamed {new_name!r} and disabled")
            key = new_name.lower()
        seen.add(key)
    op.create_index("uq_people_username_lower", "people", [sa.text("lower(username)")], unique=True)
    op.create_table(
        "revoked_tokens",
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("person_id", sa.Integer(), nullable=False),
        sa.Column("expires_at", sa.Float(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["person_id"], ["people.id"], name=op.f("fk_revoked_tokens_person_id_people")
        ),
        sa.PrimaryKeyConstraint("token_hash", name=op.f("pk_revoked_tokens")),
    )


def downgrade() -> None:
    op.drop_table("revoked_tokens")
    op.drop_index("uq_people_username_lower", table_name="people")
    with op.batch_alter_table("people") as batch:
        batch.drop_column("tokens_valid_after")
        batch.drop_column("disabled")
