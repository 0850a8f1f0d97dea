"""Contract edges (issue 12, item 5): JSON numbers only in controls, a forged token's huge
subject, a full disk, a read-only data folder."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from datetime import timedelta
from pathlib import Path

import jwt
import pytest
from api_support import REPO, free_port, labels_body
from sqlalchemy import event, func, select

from backend.db.base import utcnow
from backend.db.migrate import upgrade
from backend.db.models import Label


def _take(world, headers) -> dict:
    r = world.client.post("/api/v1/assignments", headers=headers)
    assert r.status_code == 201, r.text
    return r.json()


@pytest.mark.parametrize(
    "bad",
    [["0.1", 0, 0, 0], [False, 0, 0, 0], [0, True, 0, 0], [0, 0, None, 0], [0, 0, 0, "0"]],
    ids=["string", "false", "true", "null", "zero-string"],
)
def test_controls_must_be_json_numbers(world, bad):
    run_id = world.run()
    world.rollout(run_id, "crowd", n=5)
    crowd = world.user("crowd")
    a = _take(world, crowd)
    body = labels_body([f["frame_id"] for f in a["frames"]])
    body["labels"][2]["control"] = bad
    r = world.client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels", json=body, headers=crowd
    )
    assert r.status_code == 422, r.text
    locs = [e["loc"] for e in r.json()["detail"]]
    assert any(loc[:4] == ["body", "labels", 2, "control"] for loc in locs), locs
    with world.db.session(write=False) as session:
        assert session.scalar(select(func.count()).select_from(Label)) == 0
    # JSON integers are numbers: the same body with 0 instead of the bad value is stored.
    body["labels"][2]["control"] = [0, 0, 0, 0]
    ok = world.client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels", json=body, headers=crowd
    )
    assert ok.status_code == 201, ok.text


@pytest.mark.parametrize(
    "path", ["/api/v1/tutorial/sim/step", "/api/v1/tutorial/practice/1/answer"]
)
def test_tutorial_controls_must_be_json_numbers(world, path):
    crowd = world.user("crowd")
    r = world.client.post(path, json={"control": ["0.1", 0, 0, 0]}, headers=crowd)
    assert r.status_code == 422, r.text


def _forged(settings, sub: str) -> dict[str, str]:
    now = utcnow()
    token = jwt.encode(
        {"sub": sub, "exp": int((now + timedelta(minutes=5)).timestamp())},
        settings.secret,
        algorithm="HS256",
    )
    return {"Authorization": f"Bearer {token}"}


@pytest.mark.parametrize("sub", ["1" * 40, str(2**31), "0", "-1", "9" * 5000, "1e3"])
def test_a_token_whose_subject_is_no_id_is_401(world, settings, sub):
    r = world.client.get("/api/v1/me", headers=_forged(settings, sub))
    assert r.status_code == 401, r.text
    assert r.json()["detail"] == "invalid token"


def test_a_full_database_says_storage_full_and_health_reports_it(world, db, backend):
    if backend != "sqlite":
        pytest.skip("the full disk is simulated with SQLite's max_page_count")
    run_id = world.run()
    world.rollout(run_id, "crowd")
    crowd = world.user("crowd")
    a = _take(world, crowd)
    assert world.client.get("/api/v1/health").json() == {"status": "ok"}

    # No new connection may grow the file: SQLITE_FULL on the first page a write needs.
    def _cap(dbapi_connection, _record):
        pages = dbapi_connection.execute("PRAGMA page_count").fetchone()[0]
        dbapi_connection.execute(f"PRAGMA max_page_count={pages}")

    for engine in db.engines:
        event.listen(engine, "connect", _cap)
        engine.dispose()
    body = labels_body([f["frame_id"] for f in a["frames"]])
    r = world.client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels", json=body, headers=crowd
    )
    assert r.status_code == 507, r.text
    assert r.json()["detail"].startswith("storage full")
    health = world.client.get("/api/v1/health")
    assert health.status_code == 503
    assert health.json()["status"] == "storage full"

    for engine in db.engines:
        event.remove(engine, "connect", _cap)
        engine.dispose()
    with db.session(write=False) as session:
        assert session.scalar(select(func.count()).select_from(Label)) == 0


def test_health_reports_storage_full_when_the_data_folder_has_too_little_space(db_url, tmp_path):
    from database_support import cheap_settings
    from fastapi.testclient import TestClient

    from backend.api.app import create_app

    settings = cheap_settings(tmp_path / "data", db_url, storage_min_free_bytes=2**62)
    app = create_app(settings)
    try:
        with TestClient(app) as client:
            r = client.get("/api/v1/health")
            assert r.status_code == 503
            assert r.json()["status"] == "storage full"
            assert str(settings.data_dir) in r.json()["detail"]
    finally:
        app.state.db.dispose()


def _readonly_command(data_dir: Path, command: list[str]) -> list[str]:
    """`command` with `data_dir` read-only: by its mode for a normal user; root ignores modes,
    so for root a read-only bind mount in a private mount namespace."""
    if os.geteuid() != 0:
        data_dir.chmod(0o555)
        return command
    if shutil.which("unshare") is None:
        pytest.skip("running as root without unshare: cannot make a folder read-only")
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip("cannot make a private mount namespace (unshare -m)")
    quoted = " ".join(f"'{part}'" for part in command)
    return [
        "unshare",
        "-m",
        "sh",
        "-c",
        f"mount --bind -o ro '{data_dir}' '{data_dir}' && exec {quoted}",
    ]


def test_a_read_only_data_folder_is_one_line_naming_it():
    base = Path(tempfile.mkdtemp(prefix="ladder-ro-"))
    data_dir = base / "data"
    try:
        upgrade(f"sqlite:///{data_dir / 'ladder.db'}")
        env = dict(os.environ, LADDER_DATA_DIR=str(data_dir), LADDER_SECRET_KEY="k" * 40)
        env.pop("DATABASE_URL", None)
        env.pop("LADDER_DATABASE_URL", None)
        command = _readonly_command(
            data_dir, [str(REPO / ".venv/bin/ladder"), "serve", "--port", str(free_port())]
        )
        result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=120)
        assert result.returncode == 2, result.stderr
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1, result.stderr
        assert str(data_dir) in lines[0] and "not writable" in lines[0]
        assert result.stdout == ""
    finally:
        data_dir.chmod(0o755)
        shutil.rmtree(base, ignore_errors=True)
