"""Fixtures for the pages' server side without a browser: a frame store and the app in-process
(the test's migrated database, `db`, is tests/conftest.py's: SQLite and PostgreSQL)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from database_support import cheap_settings
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.db.frames import FrameStore
from backend.db.migrate import upgrade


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
