"""SQLite write paths of the server: a write that must not wait (on the event loop), the
thread-pool fallback while another process holds the write lock, and WAL checkpoints moved
off the committing request."""

from __future__ import annotations

import sqlite3
import threading
import time

import httpx
import pytest
from api_support import labels_body
from sqlalchemy import text

from backend.db.session import Database, WriteLockBusy


def _path(url: str) -> str:
    return url.removeprefix("sqlite:///")


@pytest.fixture
def sqlite_url(sqlite_template, tmp_path) -> str:
    path = tmp_path / "ladder.db"
    path.write_bytes(sqlite_template.read_bytes())
    return f"sqlite:///{path}"


def test_try_write_now_runs_and_commits_when_the_lock_is_free(sqlite_url):
    db = Database(sqlite_url)
    try:
        db.try_write_now(lambda c: c.exec_driver_sql("CREATE TABLE t (x INTEGER)"))
        db.try_write_now(lambda c: c.exec_driver_sql("INSERT INTO t VALUES (1)"))
        with pytest.raises(ZeroDivisionError):
            db.try_write_now(lambda c: (c.exec_driver_sql("INSERT INTO t VALUES (2)"), 1 / 0))
        with db.connection(write=False) as c:
            assert c.exec_driver_sql("SELECT x FROM t").scalars().all() == [1]  # 2 rolled back
            # the connection keeps its busy timeout for everyone else
            assert c.exec_driver_sql("PRAGMA busy_timeout").scalar() == 5000
    finally:
        db.dispose()


def test_try_write_now_refuses_at_once_while_another_process_writes(sqlite_url):
    db = Database(sqlite_url, sqlite_busy_timeout_ms=5000)
    other = sqlite3.connect(_path(sqlite_url), isolation_level=None)
    other.execute("BEGIN IMMEDIATE")
    ran = []
    try:
        started = time.monotonic()
        with pytest.raises(WriteLockBusy):
            db.try_write_now(lambda c: ran.append(1))
        assert time.monotonic() - started < 1.0  # did not sit out the 5 s busy timeout
        assert ran == []
    finally:
        other.execute("ROLLBACK")
        other.close()
        db.dispose()


def test_try_write_now_refuses_while_a_thread_of_this_process_writes(sqlite_url):
    db = Database(sqlite_url)
    inside, release = threading.Event(), threading.Event()

    def hold() -> None:
        with db.connection():
            inside.set()
            release.wait(10)

    holder = threading.Thread(target=hold)
    holder.start()
    try:
        assert inside.wait(10)
        with pytest.raises(WriteLockBusy):
            db.try_write_now(lambda c: None)
    finally:
        release.set()
        holder.join()
        db.dispose()


@pytest.mark.parametrize("backend", ["sqlite"])
def test_labelling_waits_for_another_process_holding_the_lock_then_succeeds(world, server_factory):
    """The worker holding SQLite's write lock: takes and submits go through the thread pool,
    wait for it, and succeed; meanwhile the event loop stays free (health answers at once)."""
    server = server_factory(world.settings)
    headers = world.user("crowd")
    run_id = world.run()
    _, frame_ids = world.rollout(run_id)
    other = sqlite3.connect(_path(world.settings.sqlalchemy_url), isolation_level=None)
    other.execute("BEGIN IMMEDIATE")
    with httpx.Client(base_url=server.url, timeout=30) as client:
        client.get("/api/v1/me", headers=headers).raise_for_status()  # the account is cached
        results = {}

        def take() -> None:
            results["take"] = client.post("/api/v1/assignments", headers=headers)

        taker = threading.Thread(target=take)
        taker.start()
        time.sleep(0.5)
        assert "take" not in results  # waiting for the lock ...
        started = time.monotonic()
        with httpx.Client(base_url=server.url, timeout=5) as second:
            assert second.get("/api/v1/health").status_code == 200
        assert time.monotonic() - started < 0.5  # ... but not on the event loop
        other.execute("ROLLBACK")
        other.close()
        taker.join(30)
        r = results["take"]
        assert r.status_code == 201, r.text
        a = r.json()
        assert sorted(f["frame_id"] for f in a["frames"]) == sorted(frame_ids)
        s = client.post(
            f"/api/v1/assignments/{a['assignment_id']}/labels",
            json=labels_body(frame_ids),
            headers=headers,
        )
        assert s.status_code == 201, s.text


def test_background_checkpoints_keep_commits_from_checkpointing(sqlite_url):
    db = Database(sqlite_url, background_checkpoints=True)
    try:
        with db.connection() as c:
            assert c.exec_driver_sql("PRAGMA wal_autocheckpoint").scalar() == 0
            c.exec_driver_sql("CREATE TABLE t (x BLOB)")
        for _ in range(50):
            with db.connection() as c:
                c.exec_driver_sql("INSERT INTO t VALUES (?)", (b"x" * 20_000,))
        deadline = time.monotonic() + 10
        while True:  # the daemon thread copies the WAL into the database file
            with db.engine.connect() as c:
                _, log_frames, done = c.exec_driver_sql("PRAGMA wal_checkpoint(PASSIVE)").one()
            if log_frames == done or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        assert log_frames == done
    finally:
        db.dispose()
    plain = Database(sqlite_url)
    try:
        with plain.connection(write=False) as c:
            assert c.exec_driver_sql("PRAGMA wal_autocheckpoint").scalar() == 1000
            assert c.execute(text("SELECT count(*) FROM t")).scalar() == 50
    finally:
        plain.dispose()
