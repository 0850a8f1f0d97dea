"""`ladder migrate`, `ladder users create`, `ladder serve` as a user runs them: subprocesses."""

from __future__ import annotations

import os
import signal
import subprocess

import httpx
import pytest
from api_support import REPO, free_port

from backend.health import wait_until_healthy

LADDER = str(REPO / ".venv/bin/ladder")


def _env(data_dir, db_url: str | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("DATABASE_URL", None)
    env.update(
        LADDER_DATA_DIR=str(data_dir),
        LADDER_ARGON2_MEMORY_KIB="8",
        LADDER_ARGON2_TIME_COST="1",
        LADDER_ARGON2_PARALLELISM="1",
    )
    if db_url:
        env["DATABASE_URL"] = db_url
    return env


def _ladder(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run([LADDER, *args], env=env, capture_output=True, text=True, timeout=120)


def _create_user(
    username: str, password: str, role: str, env: dict[str, str]
) -> subprocess.CompletedProcess:
    return _ladder(
        "users", "create", "--username", username, "--password", password, "--role", role, env=env
    )


def test_migrate_then_create_users_on_the_default_sqlite(tmp_path):
    env = _env(tmp_path / "data")
    refused = _create_user("ada", "long enough", "admin", env)
    assert refused.returncode == 2
    assert "ladder migrate" in refused.stderr
    migrated = _ladder("migrate", env=env)
    assert migrated.returncode == 0, migrated.stderr
    assert (tmp_path / "data" / "ladder.db").exists()
    created = _create_user("ada", "long enough", "admin", env)
    assert created.returncode == 0, created.stderr
    assert "ada" in created.stdout
    again = _create_user("ada", "long enough", "crowd", env)
    assert again.returncode == 2 and "taken" in again.stderr
    weak = _create_user("bob", "short", "crowd", env)
    assert weak.returncode == 2 and "password" in weak.stderr
    assert "ada\tadmin" in _ladder("users", "list", env=env).stdout
    assert _ladder("migrate", env=env).returncode == 0  # idempotent


def test_migrate_on_the_given_database_url(db_url, tmp_path, backend):
    env = _env(tmp_path / "data", db_url)
    r = _ladder("migrate", env=env)
    assert r.returncode == 0, r.stderr
    assert _create_user("eve", "long enough", "expert", env).returncode == 0


def test_serve_starts_and_answers(tmp_path):
    env = _env(tmp_path / "data")
    assert _ladder("migrate", env=env).returncode == 0
    assert _create_user("ada", "long enough", "admin", env).returncode == 0
    port = free_port()
    server = subprocess.Popen(
        [LADDER, "serve", "--host", "127.0.0.1", "--port", str(port)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        url = f"http://127.0.0.1:{port}"
        if not wait_until_healthy(url, timeout=30, process=server):
            server.kill()  # read its output once it has stopped: a live server's never ends
            pytest.fail(f"the server did not answer: {server.communicate()[0]}")
        token = httpx.post(
            f"{url}/api/v1/auth/token", data={"username": "ada", "password": "long enough"}
        ).json()["access_token"]
        me = httpx.get(f"{url}/api/v1/me", headers={"Authorization": f"Bearer {token}"})
        assert me.json() == {"username": "ada", "role": "admin", "tier": None}
        assert httpx.get(f"{url}/openapi.json").json()["info"]["title"] == "Ladder"
    finally:
        server.terminate()
        server.wait(timeout=20)
    # uvicorn shuts down gracefully, then re-raises the SIGTERM it caught.
    assert server.returncode in (0, -signal.SIGTERM)


def test_serve_refuses_an_unmigrated_database(tmp_path):
    r = _ladder("serve", "--port", str(free_port()), env=_env(tmp_path / "data"))
    assert r.returncode == 2
    assert "ladder migrate" in r.stderr
