"""A per-state run with people in its chain, through the real handlers and the HTTP API: the
analytical tier labels in the worker what the router sends it, and a crowd worker's assignment
holds only the frames sent to the crowd (with the whole roll-out beside them to see); labelling
a frame not sent is refused, what is bought is charged, and the run goes to done; its LeRobot
export holds, per tier, just the frames sent to that tier."""

from __future__ import annotations

import io
import tarfile

import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from backend.api.app import create_app
from backend.db.ledger import costs_for_run
from backend.db.models import FrameRoute, Label
from backend.db.people import create_person
from backend.db.runs import get_run
from backend.sim.limits import T
from backend.supervisors.tiers import cost_per_label

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]

PASSWORD = "a long enough password"
ROUTED_TO_PEOPLE = {
    "tiers": [{"tier": "crowd", "demos": 4}],
    "routes": ["analytical"],
    "rollouts_per_round": 2,
    "max_rounds_per_tier": 2,
    "overlap_rollouts": 2,
    "audit_rate": 0.3,
    "max_miss": 0.5,
    "members": 2,
    "gate_rate": 0.5,
    "seed": 7,
}


def submit(client, assignment: dict, frames: list[dict], headers: dict):
    """Each frame labelled with the policy's own action."""
    labels = [{"frame_id": f["frame_id"], "control": f["policy_control"]} for f in frames]
    path = f"/api/v1/assignments/{assignment['assignment_id']}/labels"
    return client.post(path, json={"labels": labels}, headers=headers)


def test_people_label_only_the_frames_routed_to_their_tier(db, settings, make_worker, make_run):
    run_id = make_run(**ROUTED_TO_PEOPLE)
    with db.session() as session:
        create_person(session, "cara", PASSWORD, "crowd", settings)
        create_person(session, "ada", PASSWORD, "admin", settings)
    partial, charged = [], 0.0
    with TestClient(create_app(settings)) as client:
        r = client.post("/api/v1/auth/token", data={"username": "cara", "password": PASSWORD})
        crowd = {"Authorization": f"Bearer {r.json()['access_token']}"}
        for _ in range(6):  # the worker until it waits for people, then the people
            make_worker().run(idle_exit_seconds=1.0)
            with db.session(write=False) as session:
                if get_run(session, run_id).status == "done":
                    break
            while (r := client.post("/api/v1/assignments", headers=crowd)).status_code == 201:
                a = r.json()
                frames = a["frames"]
                context = a.get("context_frames")
                if context is not None:
                    partial.append(a)
                    assert [f["frame_id"] for f in context if f["to_label"]] == [
                        f["frame_id"] for f in frames
                    ]
                    other = next(f for f in context if not f["to_label"])
                    refused = submit(client, a, [*frames, other], crowd)
                    assert refused.status_code == 422, refused.text
                    assert "not one of this assignment" in refused.text
                done = submit(client, a, frames, crowd)
                assert done.status_code == 201, done.text
                assert done.json()["cost"] == pytest.approx(len(frames) * cost_per_label("crowd"))
                charged += done.json()["cost"]
    assert partial, "round 2's assignments hold some of their roll-outs' frames"
    with db.session(write=False) as session:
        run = get_run(session, run_id)
        assert (run.status, run.error) == ("done", None)
        routes = list(session.scalars(select(FrameRoute).where(FrameRoute.run_id == run_id)))
        sent = sum(r.audited or r.chosen == "crowd" for r in routes)
        stored = session.scalar(
            select(func.count())
            .select_from(Label)
            .where(Label.run_id == run_id, Label.tier == "crowd")
        )
        assert stored == sent
        assert costs_for_run(session, run_id).by_tier["crowd"].cost == pytest.approx(charged)
        sent_to = {
            tier: {(r.rollout_id, r.frame_id) for r in routes if r.sent_to(tier)}
            for tier in ("analytical", "crowd")
        }

    # The LeRobot export: an episode per tier's labelling of a roll-out holds just the frames
    # that tier was sent, `t` their steps, frame_index and timestamp counting the episode's own.
    exported: dict[str, set] = {"analytical": set(), "crowd": set()}
    with TestClient(create_app(settings)) as client:
        r = client.post("/api/v1/auth/token", data={"username": "ada", "password": PASSWORD})
        admin = {"Authorization": f"Bearer {r.json()['access_token']}"}
        r = client.get(f"/api/v1/runs/{run_id}/dataset?format=lerobot", headers=admin)
        assert r.status_code == 200, r.text
    with tarfile.open(fileobj=io.BytesIO(r.content)) as tar:
        data = [m for m in tar.getmembers() if m.name.endswith(".parquet") and "/data/" in m.name]
        columns = [
            "episode_index",
            "frame_index",
            "timestamp",
            "t",
            "tier",
            "rollout_id",
            "frame_id",
        ]
        rows = [
            row
            for m in data
            for row in pq.read_table(tar.extractfile(m), columns=columns).to_pylist()
        ]
    episodes: dict[int, list[dict]] = {}
    for row in rows:
        episodes.setdefault(row["episode_index"], []).append(row)
    assert any(len(e) < T for e in episodes.values()), "some episodes are partial"
    for episode in episodes.values():
        assert [row["frame_index"] for row in episode] == list(range(len(episode)))
        assert [row["timestamp"] for row in episode] == [i / 2 for i in range(len(episode))]
        ts = [row["t"] for row in episode]
        assert ts == sorted(set(ts))
        (tier,) = {row["tier"] for row in episode}
        exported[tier] |= {(row["rollout_id"], row["frame_id"]) for row in episode}
    assert exported == sent_to
