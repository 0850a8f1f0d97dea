"""Sign-in cannot be used to burn the server's CPU or to guess around the throttle (issue 12,
item 3): failures are counted per IP whatever the names, in the database every server process
shares; X-Forwarded-For is believed only from configured proxies; password hashing is bounded."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from database_support import cheap_settings
from fastapi.testclient import TestClient

from backend.api.app import create_app


def _login(client, username: str, password: str = "not the password", **headers):
    return client.post(
        "/api/v1/auth/token",
        data={"username": username, "password": password},
        headers=headers,
    )


@pytest.fixture
def two_processes(db_url, tmp_path):
    """Two server processes' apps on one database, 3 failures per IP allowed."""
    settings = cheap_settings(tmp_path / "data", db_url, login_ip_max_failures=3)
    apps = [create_app(settings), create_app(settings)]
    clients = [TestClient(app) for app in apps]
    for client in clients:
        client.__enter__()
    yield clients
    for client, app in zip(clients, apps, strict=True):
        client.__exit__(None, None, None)
        app.state.db.dispose()


def test_many_usernames_from_one_ip_are_throttled_in_every_process(two_processes):
    a, b = two_processes
    assert _login(a, "name-1").status_code == 401
    assert _login(b, "name-2").status_code == 401
    assert _login(a, "name-3").status_code == 401  # the third failure from this IP
    for client, name in ((a, "name-4"), (b, "name-5")):
        r = _login(client, name)
        assert r.status_code == 429, r.text
        assert int(r.headers["Retry-After"]) > 0


def test_x_forwarded_for_is_not_believed_unless_its_proxy_is_configured(
    world, settings, server_factory
):
    world.user("crowd", "victim")
    server = server_factory(settings)
    statuses = [
        httpx.post(
            f"{server.url}/api/v1/auth/token",
            data={"username": "victim", "password": "guess"},
            headers={"X-Forwarded-For": f"203.0.113.{i}"},
        ).status_code
        for i in range(8)
    ]
    assert statuses[: settings.login_max_failures] == [401] * settings.login_max_failures
    assert 429 in statuses, statuses


def test_a_configured_proxy_is_believed(world, settings, server_factory, monkeypatch):
    world.user("crowd", "viktor")
    monkeypatch.setenv("LADDER_TRUSTED_PROXIES", "127.0.0.1")
    server = server_factory(settings)
    statuses = [
        httpx.post(
            f"{server.url}/api/v1/auth/token",
            data={"username": "viktor", "password": "guess"},
            headers={"X-Forwarded-For": f"203.0.113.{i}"},
        ).status_code
        for i in range(8)
    ]
    assert statuses == [401] * 8  # eight clients behind the proxy, one failure each


def test_a_flood_of_sign_ins_is_bounded_and_the_rest_of_the_api_answers(
    world, settings, server_factory, monkeypatch
):
    admin = world.user("admin")
    # A real hash cost, one hash at a time, two waiting: the rest are told to come back.
    monkeypatch.setenv("LADDER_TRUSTED_PROXIES", "127.0.0.1")  # a botnet: every try a new IP
    monkeypatch.setenv("LADDER_LOGIN_HASH_CONCURRENCY", "1")
    monkeypatch.setenv("LADDER_LOGIN_MAX_WAITING", "2")
    server = server_factory(
        settings.model_copy(update={"argon2_time_cost": 2, "argon2_memory_kib": 32768})
    )

    def flood(i: int) -> int:
        return httpx.post(
            f"{server.url}/api/v1/auth/token",
            data={"username": f"random-{i}", "password": "guess"},
            headers={"X-Forwarded-For": f"198.51.100.{i}"},
            timeout=60,
        ).status_code

    with ThreadPoolExecutor(24) as pool:
        futures = [pool.submit(flood, i) for i in range(24)]
        latencies = []
        for _ in range(5):
            started = time.monotonic()
            r = httpx.get(f"{server.url}/api/v1/runs", headers=admin, timeout=60)
            latencies.append(time.monotonic() - started)
            assert r.status_code == 200
        statuses = [f.result() for f in futures]
    assert set(statuses) <= {401, 503}, statuses
    assert statuses.count(503) > 0, statuses  # refused at once rather than queued
    assert max(latencies) < 2.0, latencies


def test_a_name_that_cannot_exist_never_reaches_the_database(world):
    """The pages' sign-in calls authenticate directly: a NUL byte must not reach PostgreSQL."""
    from backend.db.people import authenticate

    with world.db.session(write=False) as session:
        assert authenticate(session, "bad\x00name", "whatever", world.settings) is None
        assert authenticate(session, "x" * 65, "whatever", world.settings) is None
