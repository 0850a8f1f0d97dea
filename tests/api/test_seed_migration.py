"""Migration s001: seeds in one unsigned range. Roll-out seeds the old code stored folded into
signed 32 bits come back as the seeds they were; a run's seed may be any unsigned 32-bit one."""

from __future__ import annotations

from sqlalchemy import text

from backend.db.migrate import alembic_config, upgrade
from backend.db.session import Database


def test_folded_rollout_seeds_are_unfolded_and_wide_seeds_fit(db_url):
    from alembic import command

    command.downgrade(alembic_config(db_url), "w001")
    db = Database(db_url)
    try:
        with db.engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO runs (id, name, tiers, strategy, epsilon, rollouts_per_round, "
                    "seed, max_rounds_per_tier, beta, options, status, round, created_at, "
                    "updated_at) VALUES (1, 'old', '[]', 'aggregate', 0, 1, 7, 1, 0, '{}', "
                    "'running', 0, CURRENT_TIMESTAMP, CURRENT_TIMESTAMP)"
                )
            )
            for rollout_id, seed in ((1, -330042300), (2, 12345)):
                conn.execute(
                    text(
                        "INSERT INTO rollouts (id, run_id, round, seed, status, created_at) "
                        "VALUES (:id, 1, 1, :seed, 'recorded', CURRENT_TIMESTAMP)"
                    ),
                    {"id": rollout_id, "seed": seed},
                )
        upgrade(db_url)
        with db.engine.begin() as conn:
            seeds = conn.execute(text("SELECT seed FROM rollouts ORDER BY id")).scalars().all()
            assert seeds == [3964924996, 12345]  # -330042300 + 2**32: the seed it was
            conn.execute(text("UPDATE runs SET seed = :seed"), {"seed": 2**32 - 1})
            assert conn.execute(text("SELECT seed FROM runs")).scalar() == 2**32 - 1
    finally:
        db.dispose()
