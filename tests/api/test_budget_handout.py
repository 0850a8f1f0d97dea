"""Budget and run state enforced when work is handed out (issue 12, item 2; API.md v1.1):
an assignment reserves its cost, nothing is handed out that the budget's remainder cannot
cover or for a paused, cancelled, done or failed run; work handed out before may be submitted
and is paid."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from datetime import timedelta

import httpx
import pytest
from api_support import PASSWORD, World, labels_body
from sqlalchemy import update

from backend.db.base import utcnow
from backend.db.models import Assignment, LabelTask
from backend.db.runs import update_run_state

# The expert's default cost: 1.0 per 100-label demonstration, so one roll-out costs 1.0.
EXPERT_TIERS = [{"tier": "analytical", "demos": 10}, {"tier": "expert", "demos": 10}]


def _take(world: World, headers) -> httpx.Response:
    return world.client.post("/api/v1/assignments", headers=headers)


def _submit(world: World, headers, assignment: dict) -> httpx.Response:
    body = labels_body([f["frame_id"] for f in assignment["frames"]])
    return world.client.post(
        f"/api/v1/assignments/{assignment['assignment_id']}/labels", json=body, headers=headers
    )


def _total(world: World, admin, run_id: int) -> float:
    return world.client.get(f"/api/v1/runs/{run_id}/costs", headers=admin).json()["total"]


def test_a_zero_budget_hands_out_nothing(world: World):
    run_id = world.run(EXPERT_TIERS, budget=0)
    world.rollout(run_id, "expert")
    expert = world.user("expert")
    r = _take(world, expert)
    assert r.status_code == 204, r.text
    assert _total(world, world.user("admin"), run_id) == 0


def test_assignments_reserve_their_cost_until_submitted_or_lapsed(world: World):
    admin = world.user("admin")
    run_id = world.run(EXPERT_TIERS, budget=1.5)
    for seed in range(3):
        world.rollout(run_id, "expert", seed=seed)
    first, second = world.user("expert"), world.user("expert")
    a = _take(world, first)
    assert a.status_code == 201, a.text
    # 1.0 reserved of 1.5: the next roll-out (1.0) does not fit.
    assert _take(world, second).status_code == 204
    submitted = _submit(world, first, a.json())
    assert submitted.status_code == 201 and submitted.json()["cost"] == pytest.approx(1.0)
    assert _take(world, second).status_code == 204  # 1.0 spent, 0.5 left
    assert _total(world, admin, run_id) == pytest.approx(1.0)

    world.client.patch(f"/api/v1/runs/{run_id}/budget", json={"budget": 3.0}, headers=admin)
    b = _take(world, second)
    assert b.status_code == 201
    third = world.user("expert")
    c = _take(world, third)
    assert c.status_code == 201  # 1.0 spent + 1.0 reserved + 1.0 = 3.0
    # A lapsed lease reserves nothing: its roll-out goes to the next person.
    past = utcnow() - timedelta(seconds=1)
    with world.db.session() as session:
        task_id = session.get(Assignment, b.json()["assignment_id"]).task_id
        session.execute(
            update(Assignment).where(Assignment.task_id == task_id).values(expires_at=past)
        )
        session.execute(
            update(LabelTask).where(LabelTask.id == task_id).values(lease_expires_at=past)
        )
    again = _take(world, world.user("expert"))
    assert again.status_code == 201 and again.json()["rollout_id"] == b.json()["rollout_id"]
    assert _submit(world, third, c.json()).status_code == 201
    assert _total(world, admin, run_id) == pytest.approx(2.0)


def test_a_run_over_budget_does_not_block_other_runs_work(world: World):
    spent = world.run(EXPERT_TIERS, budget=0.5)
    world.rollout(spent, "expert")
    free = world.run(EXPERT_TIERS)
    world.rollout(free, "expert", seed=1)
    r = _take(world, world.user("expert"))
    assert r.status_code == 201 and r.json()["run_id"] == free


@pytest.mark.parametrize("action", ["pause", "cancel", "done", "failed"])
def test_nothing_is_handed_out_for_a_stopped_run_but_handed_out_work_is_paid(world: World, action):
    admin = world.user("admin")
    run_id = world.run(EXPERT_TIERS, budget=10)
    world.rollout(run_id, "expert")
    world.rollout(run_id, "expert", seed=1)
    holder, other = world.user("expert"), world.user("expert")
    a = _take(world, holder)
    assert a.status_code == 201
    if action in ("pause", "cancel"):
        r = world.client.post(f"/api/v1/runs/{run_id}/{action}", headers=admin)
        assert r.status_code == 200, r.text
    else:
        with world.db.session() as session:
            update_run_state(session, run_id, status=action)
    assert _take(world, other).status_code == 204
    paid = _submit(world, holder, a.json())
    assert paid.status_code == 201, paid.text
    assert _total(world, admin, run_id) == pytest.approx(1.0)


def test_concurrent_claims_never_overspend_the_budget(world: World, settings, server_factory):
    server = server_factory(settings)
    run_id = world.run(EXPERT_TIERS, budget=2.0)
    for seed in range(6):
        world.rollout(run_id, "expert", seed=seed)
    names = [f"budget-expert-{i}" for i in range(8)]
    for name in names:
        world.user("expert", name)

    def claim(name: str) -> int:
        with httpx.Client(base_url=server.url, timeout=60) as client:
            token = client.post(
                "/api/v1/auth/token", data={"username": name, "password": PASSWORD}
            ).json()["access_token"]
            return client.post(
                "/api/v1/assignments", headers={"Authorization": f"Bearer {token}"}
            ).status_code

    with ThreadPoolExecutor(len(names)) as pool:
        statuses = sorted(pool.map(claim, names))
    assert statuses.count(201) == 2, statuses
    assert statuses.count(204) == len(names) - 2, statuses
