"""Fixtures for the API tests: the app in-process on this test's clean database (`settings`, from
tests/conftest.py: SQLite and PostgreSQL), a test World, real server processes."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
from api_support import Server, World, start_server, stop_server
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.db.frames import FrameStore
from backend.db.session import Database
from backend.settings import Settings


@pytest.fixture
def app(settings: Settings):
    app = create_app(settings)
    yield app
    app.state.db.dispose()


@pytest.fixture
def client(app) -> Iterator[TestClient]:
    with TestClient(app) as c:
        yield c


@pytest.fixture
def db(app) -> Database:
    """The app's own database object (in place of tests/conftest.py's)."""
    return app.state.db


@pytest.fixture
def store(app) -> FrameStore:
    return app.state.frame_store


@pytest.fixture
def world(client: TestClient, db: Database, store: FrameStore, settings: Settings) -> World:
    return World(client, db, store, settings)


@pytest.fixture
def server_factory() -> Iterator[Callable[[Settings], Server]]:
    started: list[Server] = []

    def start(settings: Settings) -> Server:
        server = start_server(settings)
        started.append(server)
        return server

    yield start
    for server in started:
        stop_server(server)
