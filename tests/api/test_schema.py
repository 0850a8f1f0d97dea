"""The schema: migrations match the models, an old schema is refused, the ledger is append-only."""

from __future__ import annotations

import subprocess

import pytest
from api_support import REPO
from database_support import cheap_settings
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError

from backend.api.app import create_app
from backend.db.labelling import record_programmatic_labels
from backend.db.migrate import SchemaOutOfDate, head_revisions, upgrade
from backend.db.models import LabelTask, Rollout, RolloutStatus, Run, RunStatus, TaskStatus
from backend.db.session import Database
from backend.supervisors.tiers import Tier


def test_alembic_check_finds_no_difference_between_models_and_migrations(db_url):
    r = subprocess.run(
        [str(REPO / ".venv/bin/alembic"), "-x", f"url={db_url}", "check"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "No new upgrade operations detected" in r.stdout + r.stderr


def test_every_migration_downgrades_and_upgrades_again(db_url):
    from alembic import command

    from backend.db.migrate import alembic_config

    command.downgrade(alembic_config(db_url), "base")
    upgrade(db_url)
    db = Database(db_url)
    try:
        from backend.db.migrate import check_schema_current

        check_schema_current(db.engine)
    finally:
        db.dispose()


def test_the_app_refuses_an_out_of_date_schema_and_names_the_upgrade_command(tmp_path):
    url = f"sqlite:///{tmp_path / 'old.db'}"
    upgrade(url, "0001")  # the first revision only
    with pytest.raises(SchemaOutOfDate, match="ladder migrate"):
        create_app(cheap_settings(tmp_path / "data", url))
    with pytest.raises(SchemaOutOfDate, match="no schema"):
        create_app(cheap_settings(tmp_path / "data", f"sqlite:///{tmp_path / 'empty.db'}"))
    upgrade(url)
    app = create_app(cheap_settings(tmp_path / "data", url))
    app.state.db.dispose()
    assert head_revisions()


def test_enumerated_columns_store_the_values_and_read_back_as_the_enums(world):
    run_id = world.run()
    rollout_id, _ = world.rollout(run_id, "crowd")
    with world.db.session(write=False) as session:
        run = session.get(Run, run_id)
        rollout = session.get(Rollout, rollout_id)
        task = session.query(LabelTask).filter_by(rollout_id=rollout_id).one()
        assert (run.status, run.current_tier) == (RunStatus.pending, Tier.analytical)
        assert type(run.status) is RunStatus and type(run.current_tier) is Tier
        assert (rollout.status, task.status, task.tier) == (
            RolloutStatus.recorded,
            TaskStatus.open,
            Tier.crowd,
        )
        stored = session.execute(
            text("SELECT status, current_tier FROM runs WHERE id = :id"), {"id": run_id}
        ).one()
        assert tuple(stored) == ("pending", "analytical")
        assert type(stored[0]) is str


def test_the_cost_ledger_refuses_updates_and_deletes(world):
    run_id = world.run()
    rollout_id, _ = world.rollout(run_id, None)
    with world.db.session() as session:
        record_programmatic_labels(
            session, run_id, rollout_id, "analytical", [[0.0] * 4] * 100, "k"
        )
    for statement in ("UPDATE cost_ledger SET amount = 0", "DELETE FROM cost_ledger"):
        with pytest.raises(DBAPIError, match="append-only"), world.db.session() as session:
            session.execute(text(statement))
    with world.db.session(write=False) as session:
        assert session.execute(text("SELECT count(*), sum(amount) FROM cost_ledger")).one() == (
            1,
            pytest.approx(0.01),
        )


def test_sqlite_connections_use_wal_and_normal_sync(tmp_path):
    url = f"sqlite:///{tmp_path / 'x.db'}"
    db = Database(url, sqlite_busy_timeout_ms=1234)
    try:
        with db.session(write=False) as session:
            assert session.execute(text("PRAGMA journal_mode")).scalar() == "wal"
            assert session.execute(text("PRAGMA synchronous")).scalar() == 1  # NORMAL
            assert session.execute(text("PRAGMA busy_timeout")).scalar() == 1234
            assert session.execute(text("PRAGMA foreign_keys")).scalar() == 1
    finally:
        db.dispose()


def test_settings_generate_a_secret_once_into_the_data_folder(tmp_path):
    from backend.settings import Settings

    first = Settings(data_dir=tmp_path / "d").secret
    assert len(first) >= 32
    assert Settings(data_dir=tmp_path / "d").secret == first
    assert (tmp_path / "d" / "secret_key").stat().st_mode & 0o777 == 0o600
    assert Settings(data_dir=tmp_path / "d", secret_key="k" * 40).secret == "k" * 40
    default = Settings(data_dir=tmp_path / "d")
    assert default.sqlalchemy_url == f"sqlite:///{tmp_path / 'd' / 'ladder.db'}"
