"""Fixtures of the end-to-end tests: a fresh database (SQLite file or PostgreSQL database) and the
whole system as real processes on it (worker.local.LocalSystem)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from database_support import pg_database, pg_url

from worker.local import LocalSystem


@pytest.fixture
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A new, empty database of the backend the test is parametrised with."""
    backend = getattr(request, "param", "sqlite")
    if backend == "sqlite":
        yield f"sqlite:///{tmp_path / 'data' / 'ladder.db'}"
        return
    with pg_database("ladder_system") as name:
        yield pg_url(name)


@pytest.fixture
def system(database_url: str, tmp_path: Path) -> Iterator[LocalSystem]:
    local = LocalSystem(tmp_path / "data", database_url)
    try:
        yield local
    finally:
        local.close()
