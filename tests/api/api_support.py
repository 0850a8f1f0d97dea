"""Helpers of the API tests: cheap settings, real frames, a test World, a real server process."""

from __future__ import annotations

import itertools
import subprocess
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from fastapi.testclient import TestClient

from backend import health
from backend.db.frames import FrameStore
from backend.db.people import create_person
from backend.db.policies import add_policy_version, policy_store
from backend.db.rollouts import create_rollout, frames_of, queue_for_labelling, random_frames
from backend.db.runs import create_run
from backend.db.schemas import FrameIn, RunCreate
from backend.db.session import Database
from backend.health import free_port
from backend.settings import Settings
from backend.sim.limits import T

REPO = Path(__file__).resolve().parents[2]
PASSWORD = "correct horse battery"
counter = itertools.count()


@lru_cache(maxsize=4)
def rendered_frames(seed: int = 0, n: int = T) -> tuple[FrameIn, ...]:
    """A real roll-out's frames from the simulator (random actions), cached for the session."""
    return tuple(random_frames(n, seed))


@dataclass
class World:
    """What a test builds through the service layer, and how it talks to the API as someone."""

    client: TestClient
    db: Database
    store: FrameStore
    settings: Settings

    def user(self, role: str, username: str | None = None) -> dict[str, str]:
        """A new account with `role`; returns its Authorization headers."""
        username = username or f"{role}{next(counter)}"
        with self.db.session() as session:
            create_person(session, username, PASSWORD, role, self.settings)
        return self.login(username)

    def login(self, username: str, password: str = PASSWORD) -> dict[str, str]:
        r = self.client.post(
            "/api/v1/auth/token", data={"username": username, "password": password}
        )
        assert r.status_code == 200, r.text
        return {"Authorization": f"Bearer {r.json()['access_token']}"}

    def run(self, tiers: list[dict] | None = None, **kw) -> int:
        tiers = tiers or [
            {"tier": "analytical", "demos": 100},
            {"tier": "crowd", "demos": 60},
            {"tier": "expert", "demos": 60},
        ]
        with self.db.session() as session:
            return create_run(session, RunCreate(name="test run", tiers=tiers, **kw)).id

    def rollout(
        self, run_id: int, tier: str | None = "crowd", n: int = T, seed: int = 0
    ) -> tuple[int, list[int]]:
        """A stored roll-out (queued for `tier` if it is a human tier); (id, frame ids)."""
        with self.db.session() as session:
            rollout = create_rollout(
                session, run_id, 0, None, list(rendered_frames(seed, n)), self.store, seed=seed
            )
            if tier in ("crowd", "expert"):
                queue_for_labelling(session, rollout.id, tier)
            return rollout.id, [f.id for f in frames_of(session, rollout.id)]

    def policy_version(self, run_id: int, weights: bytes = b"w") -> None:
        """The run's first policy version (analytical, round 0) with `weights` as its file."""
        with self.db.session() as session:
            add_policy_version(
                session, run_id, "analytical", 0, weights, policy_store(self.settings.policies_dir)
            )


def labels_body(frame_ids: list[int], control: list[float] | None = None) -> dict:
    control = control or [0.05, 0.005, 0.0, 0.0]
    return {"labels": [{"frame_id": f, "control": list(control)} for f in frame_ids]}


@dataclass
class Server:
    url: str
    process: subprocess.Popen


def start_server(
    settings: Settings,
    port: int | None = None,
    timeout: float = 120.0,
    log_level: str = "warning",
    **env_extra: str,
) -> Server:
    """`ladder serve` in its own process against `settings`' database and data folder (more
    environment in `env_extra`); its output in `server.process.stdout`."""
    port = port or free_port()
    process = health.start_server(
        health.server_env(settings, **env_extra),
        port,
        log_level=log_level,
        stdout=subprocess.PIPE,
        timeout=timeout,
    )
    return Server(f"http://127.0.0.1:{port}", process)


def stop_server(server: Server) -> None:
    server.process.terminate()
    try:
        server.process.wait(timeout=15)
    except subprocess.TimeoutExpired:
        server.process.kill()
        server.process.wait()
    if server.process.stdout:
        server.process.stdout.close()
