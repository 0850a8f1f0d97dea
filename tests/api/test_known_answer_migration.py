"""Migration ka04: the practice frames leave the run made to hold them, keeping their ids, images
and answers; the downgrade makes that run again."""

from __future__ import annotations

from sqlalchemy import text

from backend.db import known_answers as ka
from backend.db.migrate import alembic_config, upgrade
from backend.db.session import Database

_NAME = "Known-answer frames (simulated expert)"
_RUN = (
    "INSERT INTO runs (id, name, tiers, strategy, epsilon, rollouts_per_round, seed,"
    " max_rounds_per_tier, beta, options, status, round, created_at, updated_at)"
    " VALUES (:id, :name, '[]', 'aggregate', 0, 0, 0, 0, 0, :options, :status, 0,"
    " CURRENT_TIMESTAMP, CURRENT_TIMESTAMP)"
)
_ROLLOUT = (
    "INSERT INTO rollouts (id, run_id, round, tier, status, created_at)"
    " VALUES (:id, :run_id, 0, 'sim_expert', 'recorded', CURRENT_TIMESTAMP)"
)
_FRAME = (
    "INSERT INTO frames (id, rollout_id, t, image_key, state, policy_control)"
    " VALUES (:id, :rollout_id, :t, :key, '[0.0, 0.3, 0.05, 0.0]', '[0.0, 0.0, 0.0, 0.0]')"
)
_ANSWER = (
    "INSERT INTO known_answers (id, frame_id, expert_control, source, scene_seed, created_at,"
    " purpose) VALUES (:id, :frame_id, '[0.01, 0.0, 0.0, 0.0]', 'sim_expert', 7,"
    " CURRENT_TIMESTAMP, :purpose)"
)


def _frames(conn) -> list[tuple]:
    return [
        tuple(row)
        for row in conn.execute(text("SELECT id, rollout_id, t, image_key FROM frames ORDER BY id"))
    ]


def test_practice_frames_leave_their_run_and_come_back_on_downgrade(db_url):
    from alembic import command

    config = alembic_config(db_url)
    command.downgrade(config, "m001")
    db = Database(db_url)
    try:
        with db.engine.begin() as conn:
            conn.execute(
                text(_RUN),
                {"id": 1, "name": "real", "options": "{}", "status": "running"},
            )
            conn.execute(
                text(_RUN),
                {
                    "id": 2,
                    "name": _NAME,
                    "options": '{"purpose": "known_answers"}',
                    "status": "done",
                },
            )
            conn.execute(text(_ROLLOUT), {"id": 1, "run_id": 1})
            conn.execute(text(_ROLLOUT), {"id": 2, "run_id": 2})
            conn.execute(text(_FRAME), {"id": 1, "rollout_id": 1, "t": 0, "key": "a" * 64})
            conn.execute(text(_FRAME), {"id": 2, "rollout_id": 2, "t": 0, "key": "b" * 64})
            conn.execute(text(_FRAME), {"id": 3, "rollout_id": 2, "t": 1, "key": "c" * 64})
            conn.execute(text(_ANSWER), {"id": 1, "frame_id": 2, "purpose": "practice"})
            conn.execute(text(_ANSWER), {"id": 2, "frame_id": 3, "purpose": "practice"})
            conn.execute(text(_ANSWER), {"id": 3, "frame_id": 1, "purpose": "quality"})
            if conn.dialect.name == "postgresql":  # ids given above: the sequences go past them
                for table in ("runs", "rollouts", "frames", "known_answers"):
                    conn.execute(
                        text(f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), 10)")
                    )
        upgrade(db_url)
        with db.engine.begin() as conn:
            assert conn.execute(text("SELECT id FROM runs")).scalars().all() == [1]
            assert conn.execute(text("SELECT id FROM rollouts")).scalars().all() == [1]
            assert _frames(conn) == [
                (1, 1, 0, "a" * 64),
                (2, None, 0, "b" * 64),
                (3, None, 1, "c" * 64),
            ]
        with db.session(write=False) as session:
            practice = ka.known_answer_frames(session)
            assert [(a.id, f.id) for a, f in practice] == [(1, 2), (2, 3)]
            assert [a.id for a in ka.list_known_answers(session)] == [1, 2]
        command.downgrade(config, "m001")
        with db.engine.begin() as conn:
            runs = conn.execute(text("SELECT id, name, status FROM runs ORDER BY id")).all()
            assert [tuple(r) for r in runs] == [(1, "real", "running"), (runs[1][0], _NAME, "done")]
            (holder,) = conn.execute(
                text("SELECT id FROM rollouts WHERE run_id = :r"), {"r": runs[1][0]}
            ).scalars()
            assert _frames(conn) == [
                (1, 1, 0, "a" * 64),
                (2, holder, 0, "b" * 64),
                (3, holder, 1, "c" * 64),
            ]
        upgrade(db_url)
        with db.engine.begin() as conn:
            assert conn.execute(text("SELECT id FROM runs")).scalars().all() == [1]
    finally:
        db.dispose()
