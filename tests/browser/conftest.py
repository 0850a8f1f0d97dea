"""Fixtures for the pages' tests in real Chromium: a real server, real data, a real browser.

- `server`: uvicorn running the app on a free port, with a temporary LADDER_DATA_DIR and its
  SQLite database migrated to head; the same database is opened here so tests set up runs and
  roll-outs through the service layer (as the worker would) and read results back.
- `browser`: Debian's Chromium driven by Playwright; `page` is a fresh context at 1280x800.
- `world`: a helper that makes people, runs and roll-outs of real simulated frames.

Screenshots go to artifacts/screenshots/ (gitignored).
"""

from __future__ import annotations

import itertools
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from browser_helpers import PASSWORD, REPO, simulated_frames
from sqlalchemy import update

from backend.health import wait_until_healthy

CHROMIUM = Path("/usr/bin/chromium")
VIEWPORT = {"width": 1280, "height": 800}
# Short page timings so polling, lease renewal and dashboard refresh happen within a test.
PAGE_TIMINGS = {
    "LADDER_PAGE_POLL_MS": "700",
    "LADDER_PAGE_RENEW_MS": "1500",
    "LADDER_PAGE_REFRESH_MS": "700",
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    base_url: str
    settings: object
    db: object
    store: object

    def url(self, path: str) -> str:
        return self.base_url + path

    def token(self, username: str, password: str = PASSWORD) -> str:
        r = httpx.post(
            self.url("/api/v1/auth/token"),
            data={"username": username, "password": password},
            timeout=30,  # as api(): a busy machine's first sign-in can take longer than 5 s
        )
        r.raise_for_status()
        return r.json()["access_token"]

    def api(self, method: str, path: str, username: str, **kwargs) -> httpx.Response:
        headers = {"Authorization": f"Bearer {self.token(username)}"}
        return httpx.request(
            method, self.url("/api/v1" + path), headers=headers, timeout=30, **kwargs
        )


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    data_dir = tmp_path_factory.mktemp("ladder-data")
    env = {
        **os.environ,
        "LADDER_DATA_DIR": str(data_dir),
        "LADDER_SECRET_KEY": "browser-tests-secret-key-of-sufficient-length",
        # Cheap password hashing: the tests sign in many times.
        "LADDER_ARGON2_TIME_COST": "1",
        "LADDER_ARGON2_MEMORY_KIB": "256",
        "LADDER_ARGON2_PARALLELISM": "1",
        **PAGE_TIMINGS,
    }
    env.pop("DATABASE_URL", None)
    env.pop("LADDER_DATABASE_URL", None)
    from backend.db.frames import FrameStore
    from backend.db.migrate import upgrade
    from backend.db.session import Database
    from backend.settings import Settings

    # The same settings as the server's, built here without touching this process's environment
    # (other tests in the session read it).
    settings = Settings(
        data_dir=data_dir,
        database_url=f"sqlite:///{data_dir / 'ladder.db'}",  # the server's default there
        secret_key=env["LADDER_SECRET_KEY"],
        argon2_time_cost=1,
        argon2_memory_kib=256,
        argon2_parallelism=1,
    )
    upgrade(settings.sqlalchemy_url)
    port = _free_port()
    log = open(data_dir / "server.log", "w")  # noqa: SIM115  (closed below)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvicorn",
            "--factory",
            "backend.api.app:create_app",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--log-level",
            "warning",
        ],
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    if not wait_until_healthy(base, timeout=60, process=proc):
        log.close()
        raise RuntimeError(f"the server did not start:\n{(data_dir / 'server.log').read_text()}")
    db = Database(settings.sqlalchemy_url)
    server = Server(base, settings, db, FrameStore(settings.frames_dir))
    # The known-answer frames, built once here (the simulated expert plans each one), so no test
    # waits for the tutorial to build them on first use.
    Data(server).known_answers()
    try:
        yield server
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
        db.dispose()


@pytest.fixture(scope="session")
def browser():
    if not CHROMIUM.exists():
        pytest.skip("Debian's chromium is not installed (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=str(CHROMIUM),
            headless=True,
            args=[
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-component-update",
            ],
        )
        yield b
        b.close()


@pytest.fixture
def context(browser):
    ctx = browser.new_context(viewport=VIEWPORT)
    # Generous: the machine running the suite may be busy with other work.
    ctx.set_default_timeout(30_000)
    yield ctx
    ctx.close()


@pytest.fixture
def page(context):
    p = context.new_page()
    errors: list[str] = []
    p.on("pageerror", lambda exc: errors.append(str(exc)))
    p.on("dialog", lambda d: errors.append(f"dialog opened: {d.message}") or d.dismiss())
    p.js_errors = errors
    yield p
    assert not errors, f"JavaScript errors or dialogs on the page: {errors}"


_names = itertools.count(1)


class Data:
    """Test data through the service layer, each test with its own names and its own run."""

    def __init__(self, server: Server):
        self.server = server

    def person(self, role: str, prefix: str | None = None) -> str:
        from backend.db.people import create_person

        name = f"{prefix or role}{next(_names)}"
        with self.server.db.session() as s:
            create_person(s, name, PASSWORD, role, self.server.settings)
        return name

    def person_named(self, username: str, role: str) -> str:
        """A person whose name the API would refuse (to prove the pages escape what they show)."""
        from backend.db.models import Person
        from backend.db.people import hash_password

        with self.server.db.session() as s:
            s.add(
                Person(
                    username=username,
                    role=role,
                    password_hash=hash_password(PASSWORD, self.server.settings),
                )
            )
        return username

    def run(
        self,
        tiers=(("analytical", 10), ("crowd", 5), ("expert", 5)),
        name: str | None = None,
        current_tier: str = "crowd",
    ) -> int:
        """A new running run; every earlier run is marked done so only this one hands out work."""
        from backend.db.models import Run
        from backend.db.runs import create_run, update_run_state
        from backend.db.schemas import RunCreate

        with self.server.db.session() as s:
            s.execute(update(Run).where(Run.status != "done").values(status="done"))
            run = create_run(
                s,
                RunCreate(
                    name=name or f"run {next(_names)}",
                    tiers=[{"tier": t, "demos": d} for t, d in tiers],
                ),
            )
            update_run_state(
                s, run.id, status="waiting_for_labels", current_tier=current_tier, round=1
            )
            return run.id

    def known_answers(self, count: int = 4) -> list[int]:
        """The known-answer frames' ids, built (by the simulated expert) if there are none."""
        from backend.db import known_answers as ka

        with self.server.db.session(write=False) as s:
            existing = [a.frame_id for a in ka.list_known_answers(s)]
        if existing:
            return existing
        generated = ka.generate_frames(count)
        with self.server.db.session() as s:
            return [a.frame_id for a in ka.add_known_answers(s, self.server.store, generated)]

    def rollout(
        self, run_id: int, n_frames: int, tier: str, seed: int = 0, *, quality: bool = False
    ) -> int:
        """A queued roll-out; with `quality`, as the worker stores one for people: its frames'
        worlds kept and a few of its own frames answered by the simulated expert."""
        from backend.db import known_answers as ka
        from backend.db.rollouts import create_rollout, queue_for_labelling

        frames = simulated_frames(n_frames, seed, worlds=quality)
        # The planner runs outside the transaction, as in the worker.
        answers = (
            ka.answer_rollout_frames([f.world_snapshot for f in frames], seed) if quality else []
        )
        with self.server.db.session() as s:
            rollout = create_rollout(
                s, run_id, 1, None, frames, self.server.store, tier=tier, seed=seed
            )
            queue_for_labelling(s, rollout.id, tier)
            if quality:
                ka.add_rollout_known_answers(s, rollout.id, answers, seed)
            return rollout.id


@pytest.fixture
def data(server) -> Data:
    return Data(server)
