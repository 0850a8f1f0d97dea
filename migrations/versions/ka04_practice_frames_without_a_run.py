"""known answers: practice frames belong to no roll-out, and no run holds them

Revision ID: ka04
Revises: m001
Create Date: 2026-12-18 08:00:00

The tutorial's practice frames were frames of one roll-out of a run made for them (named
"Known-answer frames (simulated expert)", options {"purpose": "known_answers"}, status done),
which the run lists then had to leave out. frames.rollout_id becomes nullable: a practice frame
is a frame of no roll-out (its answer in known_answers, as before); the frames keep their ids,
images and t, and the run and its roll-out are deleted. Downgrade makes the run again.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "ka04"
down_revision: str | None = "m001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_NAME = "Known-answer frames (simulated expert)"
_PURPOSE = "known_answers"

_runs = sa.table(
    "runs",
    sa.column("id", sa.Integer),
    sa.column("name", sa.String),
    sa.column("tiers", sa.JSON),
    sa.column("strategy", sa.String),
    sa.column("epsilon", sa.Float),
    sa.column("rollouts_per_round", sa.Integer),
    sa.column("seed", sa.BigInteger),
    sa.column("max_rounds_per_tier", sa.Integer),
    sa.column("beta", sa.Float),
    sa.column("budget", sa.Float),
    sa.column("options", sa.JSON),
    sa.column("status", sa.String),
    sa.column("current_tier", sa.String),
    sa.column("round", sa.Integer),
    sa.column("created_at", sa.DateTime),
    sa.column("updated_at", sa.DateTime),
)
_rollouts = sa.table(
    "rollouts",
    sa.column("id", sa.Integer),
    sa.column("run_id", sa.Integer),
    sa.column("round", sa.Integer),
    sa.column("tier", sa.String),
    sa.column("status", sa.String),
    sa.column("created_at", sa.DateTime),
)
_frames = sa.table(
    "frames", sa.column("id", sa.Integer), sa.column("rollout_id", sa.Integer), sa.column("t")
)


def upgrade() -> None:
    with op.batch_alter_table("frames") as batch:
        batch.alter_column("rollout_id", existing_type=sa.Integer(), nullable=True)
    bind = op.get_bind()
    holders = [
        run_id
        for run_id, options in bind.execute(
            sa.select(_runs.c.id, _runs.c.options).where(_runs.c.name == _NAME)
        )
        if isinstance(options, dict) and options.get("purpose") == _PURPOSE
    ]
    if not holders:
        return
    rollouts = sa.select(_rollouts.c.id).where(_rollouts.c.run_id.in_(holders))
    bind.execute(_frames.update().where(_frames.c.rollout_id.in_(rollouts)).values(rollout_id=None))
    # The run was status done from the start, so it never had work; these would be empty.
    for name in ("label_tasks", "jobs", "run_loops"):
        table = sa.table(name, sa.column("run_id"))
        bind.execute(table.delete().where(table.c.run_id.in_(holders)))
    bind.execute(_rollouts.delete().where(_rollouts.c.run_id.in_(holders)))
    bind.execute(_runs.delete().where(_runs.c.id.in_(holders)))


def downgrade() -> None:
    bind = op.get_bind()
    practice = (
        bind.execute(
            sa.select(_frames.c.id).where(_frames.c.rollout_id.is_(None)).order_by(_frames.c.id)
        )
        .scalars()
        .all()
    )
    if practice:
        now = sa.func.current_timestamp()
        bind.execute(
            _runs.insert().values(
                name=_NAME,
                tiers=[{"tier": "sim_expert", "demos": 0, "cost_per_demo": 0.0}],
                strategy="aggregate",
                epsilon=0.0,
                rollouts_per_round=0,
                seed=0,
                max_rounds_per_tier=0,
                beta=0.0,
                budget=None,
                options={"purpose": _PURPOSE},
                status="done",
                current_tier=None,
                round=0,
                created_at=now,
                updated_at=now,
            )
        )
        run_id = bind.execute(
            sa.select(sa.func.max(_runs.c.id)).where(_runs.c.name == _NAME)
        ).scalar()
        bind.execute(
            _rollouts.insert().values(
                run_id=run_id, round=0, tier="sim_expert", status="recorded", created_at=now
            )
        )
        rollout_id = bind.execute(
            sa.select(sa.func.max(_rollouts.c.id)).where(_rollouts.c.run_id == run_id)
        ).scalar()
        # One roll-out numbers its frames 0, 1, ...: in the order they were stored.
        for t, frame_id in enumerate(practice):
            bind.execute(
                _frames.update().where(_frames.c.id == frame_id).values(rollout_id=rollout_id, t=t)
            )
    with op.batch_alter_table("frames") as batch:
        batch.alter_column("rollout_id", existing_type=sa.Integer(), nullable=False)
