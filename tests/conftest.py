"""Database fixtures shared by the test folders: a clean, migrated database per test, on SQLite
and on PostgreSQL.

Migrations run once per session into a template (a SQLite file / a PostgreSQL template database);
each test gets a copy (file copy / CREATE DATABASE ... TEMPLATE), which is both clean and fast.
Tests using the `db_url` fixture (or `settings` or `db`, built on it) run on both backends; the
PostgreSQL half carries the `postgres` marker. One backend only:
`@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)`.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from database_support import cheap_settings, pg_database, pg_url

from backend.db.migrate import upgrade
from backend.db.session import Database
from backend.settings import Settings


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("template") / "ladder.db"
    url = f"sqlite:///{path}"
    upgrade(url)
    db = Database(url)
    with db.engine.connect() as connection:
        connection.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
    db.dispose()
    return path


@pytest.fixture(scope="session")
def pg_template() -> Iterator[str]:
    with pg_database("ladder_test_tpl") as name:
        upgrade(pg_url(name))
        yield name


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def backend(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def db_url(backend: str, request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A clean database at the newest schema, on this test's backend."""
    if backend == "sqlite":
        path = tmp_path / "ladder.db"
        shutil.copyfile(request.getfixturevalue("sqlite_template"), path)
        yield f"sqlite:///{path}"
        return
    with pg_database("ladder_test", template=request.getfixturevalue("pg_template")) as name:
        yield pg_url(name)


@pytest.fixture
def settings(db_url: str, tmp_path: Path) -> Settings:
    """Cheap settings on this test's database, with a data folder of its own."""
    return cheap_settings(tmp_path / "data", db_url)


@pytest.fixture
def db(db_url: str) -> Iterator[Database]:
    """This test's database, opened (the API tests' is the app's own: tests/api/conftest.py)."""
    database = Database(db_url)
    yield database
    database.dispose()
