"""Leases that are never stranded (issue 13, bug 3; API.md v1.1): POST /assignments gives back
the caller's own open assignment before a new one (one per person and tier, on every device),
GET /assignments/current resumes it, POST /assignments/{id}/release puts the roll-out back in
the queue at once, charging nothing and freeing a budgeted run's reservation."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from datetime import timedelta

import httpx
import pytest
from api_support import PASSWORD, World, labels_body
from sqlalchemy import func, select, update

from backend import metrics
from backend.db.base import utcnow
from backend.db.models import Assignment, CostEntry, Label, LabelTask

EXPERT_TIERS = [{"tier": "analytical", "demos": 10}, {"tier": "expert", "demos": 10}]


def _take(world: World, headers, **params) -> httpx.Response:
    return world.client.post("/api/v1/assignments", headers=headers, params=params)


def _release(world: World, headers, assignment_id: str) -> httpx.Response:
    return world.client.post(f"/api/v1/assignments/{assignment_id}/release", headers=headers)


def _submit(world: World, headers, assignment: dict) -> httpx.Response:
    body = labels_body([f["frame_id"] for f in assignment["frames"]])
    return world.client.post(
        f"/api/v1/assignments/{assignment['assignment_id']}/labels", json=body, headers=headers
    )


def _charges(world: World) -> int:
    with world.db.session(write=False) as session:
        return session.scalar(select(func.count()).select_from(CostEntry))


def test_asking_again_gives_back_the_same_open_assignment_on_every_device(world: World):
    run_id = world.run()
    first, second = (world.rollout(run_id, "crowd", n=5, seed=s)[0] for s in range(2))
    world.user("crowd", "hana")
    phone, laptop = world.login("hana"), world.login("hana")  # two devices, two sessions
    a = _take(world, phone)
    assert a.status_code == 201, a.text
    a = a.json()
    assert a["rollout_id"] == first and a["resumed"] is False
    for device in (phone, laptop):
        again = _take(world, device)
        assert again.status_code == 201, again.text  # v1 clients take any 201 as their work
        assert again.json()["assignment_id"] == a["assignment_id"]
        assert again.json()["resumed"] is True
        assert again.json()["frames"] == a["frames"]
        assert again.json()["expires_at"] == a["expires_at"]  # asking does not renew
    # Someone else gets the other roll-out; she holds one assignment, not two.
    other = _take(world, world.user("crowd")).json()
    assert other["rollout_id"] == second
    with world.db.session(write=False) as session:
        held = session.scalar(
            select(func.count()).where(Assignment.rollout_id.in_([first, second]))
        )
    assert held == 2
    # Once submitted, the next request hands out new work (none is left here).
    assert _submit(world, laptop, a).status_code == 201
    assert _take(world, phone).status_code == 204


def test_current_resumes_the_open_assignment_or_says_there_is_none(world: World):
    run_id = world.run()
    world.rollout(run_id, "crowd", n=5)
    crowd = world.user("crowd")
    assert world.client.get("/api/v1/assignments/current", headers=crowd).status_code == 204
    a = _take(world, crowd).json()
    current = world.client.get("/api/v1/assignments/current", headers=crowd)
    assert current.status_code == 200, current.text
    body = current.json()
    assert body["assignment_id"] == a["assignment_id"] and body["resumed"] is True
    assert body["frames"] == a["frames"] and body["status"] == "active"
    # Not someone else's, not another tier's.
    assert (
        world.client.get("/api/v1/assignments/current", headers=world.user("crowd")).status_code
        == 204
    )
    expert = world.client.get("/api/v1/assignments/current", headers=world.user("expert"))
    assert expert.status_code == 204
    refused = world.client.get(
        "/api/v1/assignments/current", headers=crowd, params={"tier": "expert"}
    )
    assert refused.status_code == 403
    assert world.client.get("/api/v1/assignments/current").status_code == 401
    # A lapsed lease is not an open assignment: neither resumed nor handed back.
    past = utcnow() - timedelta(seconds=1)
    with world.db.session() as session:
        session.execute(
            update(Assignment).where(Assignment.id == a["assignment_id"]).values(expires_at=past)
        )
        session.execute(update(LabelTask).values(lease_expires_at=past))
    assert world.client.get("/api/v1/assignments/current", headers=crowd).status_code == 204
    fresh = _take(world, crowd).json()
    assert fresh["assignment_id"] != a["assignment_id"] and fresh["resumed"] is False
    assert _submit(world, crowd, fresh).status_code == 201
    assert world.client.get("/api/v1/assignments/current", headers=crowd).status_code == 204


def test_every_way_of_showing_an_assignment_writes_the_same_json(world: World):
    """POST /assignments (new and resumed), GET /assignments/current and GET /assignments/{id}
    answer one serialisation, byte for byte but for `resumed`, and it is AssignmentOut's."""
    run_id = world.run()
    world.rollout(run_id, "crowd", n=5)
    crowd = world.user("crowd")
    new = _take(world, crowd)
    aid = new.json()["assignment_id"]
    shown = {
        "new": new,
        "resumed": _take(world, crowd),
        "current": world.client.get("/api/v1/assignments/current", headers=crowd),
        "one": world.client.get(f"/api/v1/assignments/{aid}", headers=crowd),
    }
    resumed = {"new": "false", "resumed": "true", "current": "true", "one": "null"}
    for name, response in shown.items():
        assert response.status_code in (200, 201), (name, response.text)
        assert response.headers["content-type"] == "application/json"
        text = response.content.decode()
        assert text.startswith(f'{{"resumed":{resumed[name]},'), (name, text[:40])
        assert text.split(",", 1)[1] == new.content.decode().split(",", 1)[1], name
    body = new.json()
    assert list(body["frames"][0]["state"]) == ["rotation", "extension", "gripper", "turntable"]
    assert all(isinstance(v, float) for f in body["frames"] for v in f["state"].values())


def test_release_puts_the_rollout_back_at_once_and_charges_nothing(world: World):
    admin = world.user("admin")
    run_id = world.run()
    rollout_id, _ = world.rollout(run_id, "crowd", n=5)
    crowd, other = world.user("crowd"), world.user("crowd")
    a = _take(world, crowd).json()
    assert _take(world, other).status_code == 204  # leased
    # Only its holder may release it; an unknown id is 404.
    assert _release(world, other, a["assignment_id"]).status_code == 409
    unknown = "00000000-0000-4000-8000-000000000000"
    assert _release(world, crowd, unknown).status_code == 404
    assert _release(world, crowd, "not-a-uuid").status_code == 404
    counted = metrics.RELEASES.labels("crowd")._value.get()
    r = _release(world, crowd, a["assignment_id"])
    assert r.status_code == 204, r.text
    assert world.client.get("/api/v1/assignments/current", headers=crowd).status_code == 204
    # Back in the queue at once: the next person gets the same roll-out.
    b = _take(world, other).json()
    assert b["rollout_id"] == rollout_id and b["assignment_id"] != a["assignment_id"]
    # The released assignment can be neither submitted nor renewed; releasing it again is a
    # harmless 204 that leaves the new holder's lease alone.
    assert _submit(world, crowd, a).status_code == 409
    renew = world.client.post(f"/api/v1/assignments/{a['assignment_id']}/renew", headers=crowd)
    assert renew.status_code == 409
    assert _release(world, crowd, a["assignment_id"]).status_code == 204
    assert metrics.RELEASES.labels("crowd")._value.get() == counted + 1  # not the repeat
    assert (
        world.client.get("/api/v1/assignments/current", headers=other).json()["assignment_id"]
        == b["assignment_id"]
    )
    # Nothing charged for the released one; the submitted one is paid once.
    assert _charges(world) == 0
    assert _submit(world, other, b).status_code == 201
    assert _release(world, other, b["assignment_id"]).status_code == 409  # submitted
    costs = world.client.get(f"/api/v1/runs/{run_id}/costs", headers=admin).json()
    assert costs["by_tier"]["crowd"]["labels"] == 5 and _charges(world) == 1
    with world.db.session(write=False) as session:
        by = set(session.scalars(select(Label.assignment_id).where(Label.run_id == run_id)))
    assert by == {b["assignment_id"]}


def test_release_frees_the_budget_reservation(world: World):
    run_id = world.run(EXPERT_TIERS, budget=1.5)  # one expert roll-out costs 1.0
    for seed in range(2):
        world.rollout(run_id, "expert", seed=seed)
    first, second = world.user("expert"), world.user("expert")
    a = _take(world, first).json()
    assert _take(world, second).status_code == 204  # 1.0 of 1.5 reserved
    assert _release(world, first, a["assignment_id"]).status_code == 204
    b = _take(world, second)
    assert b.status_code == 201, b.text  # the reservation went with the lease
    assert _take(world, first).status_code == 204  # and the new one holds it now
    assert _submit(world, second, b.json()).json()["cost"] == pytest.approx(1.0)


def test_one_open_assignment_per_tier_even_when_another_run_is_asked_for(world: World):
    run_a, run_b = world.run(), world.run()
    world.rollout(run_a, "crowd", n=5)
    world.rollout(run_b, "crowd", n=5)
    crowd = world.user("crowd")
    a = _take(world, crowd, run_id=run_a).json()
    # Asking for run B's work while holding run A's: refused, naming the one held.
    refused = _take(world, crowd, run_id=run_b)
    assert refused.status_code == 409, refused.text
    assert a["assignment_id"] in refused.json()["detail"]
    assert _take(world, crowd, run_id=run_a).json()["assignment_id"] == a["assignment_id"]
    assert _release(world, crowd, a["assignment_id"]).status_code == 204
    assert _take(world, crowd, run_id=run_b).json()["run_id"] == run_b


def test_one_persons_requests_at_the_same_instant_get_one_assignment(world: World, server_factory):
    run_id = world.run()
    for seed in range(4):
        world.rollout(run_id, "crowd", n=3, seed=seed)
    world.user("crowd", "ines")
    server = server_factory(world.settings)
    n = 6
    with httpx.Client(base_url=server.url) as client:
        tokens = [
            client.post(
                "/api/v1/auth/token", data={"username": "ines", "password": PASSWORD}
            ).json()["access_token"]
            for _ in range(n)
        ]
    barrier = threading.Barrier(n)

    def claim(token: str) -> tuple[int, str]:
        with httpx.Client(base_url=server.url, timeout=30) as client:
            client.get("/api/v1/health")
            barrier.wait()
            r = client.post("/api/v1/assignments", headers={"Authorization": f"Bearer {token}"})
            return r.status_code, r.json()["assignment_id"]

    with ThreadPoolExecutor(n) as pool:
        results = list(pool.map(claim, tokens))
    assert {status for status, _ in results} == {201}
    assert len({assignment for _, assignment in results}) == 1
