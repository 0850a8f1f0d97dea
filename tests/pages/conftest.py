"""Fixtures for the pages' server side without a browser: this test's migrated database (`db_url`,
from tests/conftest.py: SQLite and PostgreSQL), and the app in-process."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from pages_support import cheap_settings

from backend.api.app import create_app
from backend.db.frames import FrameStore
from backend.db.migrate import upgrade
from backend.db.session import Database


@pytest.fixture
def db(db_url: str) -> Iterator[Database]:
    database = Database(db_url)
    yield database
    database.dispose()


@pytest.fixture
def store(tmp_path: Path) -> FrameStore:
    return FrameStore(tmp_path / "frames")


@pytest.fixture
def app_client(tmp_path: Path) -> Iterator[TestClient]:
    url = f"sqlite:///{tmp_path / 'app.db'}"
    upgrade(url)
    app = create_app(cheap_settings(tmp_path, url))
    with TestClient(app) as client:
        client.app_state = app.state
        yield client
