"""Helpers for the pages' server-side tests (a unique module name: tests/ folders are not
packages, so every folder's conftest.py is a module named conftest)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from database_support import cheap_settings
from fastapi.testclient import TestClient

from backend.db import known_answers as ka
from backend.db.frames import FrameStore
from backend.db.people import create_person
from backend.db.rollouts import create_rollout, queue_for_labelling
from backend.db.runs import create_run, update_run_state
from backend.db.schemas import FrameIn, RunCreate
from backend.db.session import Database

PASSWORD = "pages-test-password"


def frames(n: int, seed: int = 0) -> list[FrameIn]:
    """n small synthetic frames (distinct images) with plausible states and controls."""
    rng = np.random.default_rng(seed)
    out = []
    for t in range(n):
        image = np.zeros((250, 250, 3), dtype=np.uint8)
        image[t % 250, :, 0] = 255
        image[:, int(rng.integers(250)), 1] = 200
        out.append(
            FrameIn(
                image=image, state=[0.01 * t, 0.2, 0.1, 0.0], policy_control=[0.0, 0.005, 0.0, 0.0]
            )
        )
    return out


def person(db: Database, name: str, role: str) -> int:
    with db.session() as s:
        return create_person(s, name, PASSWORD, role, cheap_settings(Path("."), "sqlite://")).id


def queued_rollout(db: Database, store: FrameStore, n: int = 5, tier: str = "crowd") -> int:
    with db.session() as s:
        run = create_run(s, RunCreate(name="r", tiers=[{"tier": tier, "demos": 5}]))
        update_run_state(s, run.id, status="waiting_for_labels", current_tier=tier, round=1)
        rollout = create_rollout(s, run.id, 1, None, frames(n, seed=run.id), store, tier=tier)
        queue_for_labelling(s, rollout.id, tier)
        return run.id


def token(client: TestClient, username: str) -> dict[str, str]:
    r = client.post("/api/v1/auth/token", data={"username": username, "password": PASSWORD})
    assert r.status_code == 200, r.text
    return {"Authorization": f"Bearer {r.json()['access_token']}"}


def build_known_answers(db, store, n: int = 3) -> list[ka.KnownAnswer]:
    expert = [[0.05 * (k + 1), 0.01, 0.0, 0.0] for k in range(n)]
    generated = [
        ka.GeneratedFrame(f, e, k)
        for k, (f, e) in enumerate(zip(frames(n, 99), expert, strict=True))
    ]
    with db.session() as s:
        return ka.add_known_answers(s, store, generated)
