"""'I can't tell' on a frame, a person's own record, and the tutorial before real work, over HTTP.

A frame flagged `unsure` is in the body like every frame but is neither stored as a label (so no
dataset or training sees it) nor charged; it is recorded per assignment. GET /me/submissions
gives the person's own roll-outs and the ledger's total for them. With require_tutorial, work is
handed out only after every practice frame of the tutorial has been answered."""

from __future__ import annotations

import pytest
from api_support import labels_body, rendered_frames
from sqlalchemy import func, select

from backend.db.models import CostEntry, Label, UnsureFrame


def _take(world, headers) -> dict:
    r = world.client.post("/api/v1/assignments", headers=headers)
    assert r.status_code == 201, r.text
    return r.json()


def _body(frame_ids: list[int], unsure: set[int]) -> dict:
    body = labels_body(frame_ids)
    for label in body["labels"]:
        if label["frame_id"] in unsure:
            label["unsure"] = True
    return body


def test_unsure_frames_are_recorded_not_stored_or_charged_and_a_retry_is_the_same(world):
    run_id = world.run()
    _, frame_ids = world.rollout(run_id, "crowd", n=10)
    crowd = world.user("crowd")
    a = _take(world, crowd)
    unsure = set(frame_ids[3:6])
    url = f"/api/v1/assignments/{a['assignment_id']}/labels"
    r = world.client.post(url, json=_body(frame_ids, unsure), headers=crowd)
    assert r.status_code == 201, r.text
    per_label = 0.1 / 100  # the crowd's default: 0.1 per 100-frame demonstration
    assert r.json()["labels"] == 7
    assert r.json()["cost"] == pytest.approx(7 * per_label)
    with world.db.session(write=False) as s:
        stored = set(s.scalars(select(Label.frame_id).where(Label.run_id == run_id)))
        flagged = set(s.scalars(select(UnsureFrame.frame_id)))
        charged = s.scalar(select(func.sum(CostEntry.amount)).where(CostEntry.run_id == run_id))
    assert stored == set(frame_ids) - unsure
    assert flagged == unsure
    assert charged == pytest.approx(7 * per_label)
    # The dataset has only the labels stored.
    admin = world.user("admin")
    rows = world.client.get(
        f"/api/v1/runs/{run_id}/dataset", params={"format": "jsonl"}, headers=admin
    ).text.splitlines()
    assert len(rows) == 7
    # The same body again: 200, the same answer, nothing more; other flags: 409.
    again = world.client.post(url, json=_body(frame_ids, unsure), headers=crowd)
    assert again.status_code == 200 and again.json() == r.json()
    other = world.client.post(url, json=_body(frame_ids, unsure - {frame_ids[3]}), headers=crowd)
    assert other.status_code == 409
    with world.db.session(write=False) as s:
        assert s.scalar(select(func.count()).select_from(UnsureFrame)) == 3


def test_unsure_must_be_a_boolean_and_the_frame_still_needs_its_entry(world):
    run_id = world.run()
    _, frame_ids = world.rollout(run_id, "crowd", n=4)
    crowd = world.user("crowd")
    a = _take(world, crowd)
    url = f"/api/v1/assignments/{a['assignment_id']}/labels"
    body = labels_body(frame_ids)
    body["labels"][0]["unsure"] = "yes"
    r = world.client.post(url, json=body, headers=crowd)
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "labels", 0, "unsure"]
    # Leaving the unsure frame out is a missing frame, not "unsure".
    body = _body(frame_ids[1:], set())
    assert world.client.post(url, json=body, headers=crowd).status_code == 422
    with world.db.session(write=False) as s:
        assert s.scalar(select(func.count()).select_from(UnsureFrame)) == 0
        assert s.scalar(select(func.count()).select_from(Label)) == 0


def test_my_submissions_lists_my_rollouts_and_the_ledgers_total(world):
    run_id = world.run()
    crowd, other = world.user("crowd"), world.user("crowd")
    r = world.client.get("/api/v1/me/submissions", headers=crowd)
    assert r.status_code == 200
    assert r.json()["rollouts"] == 0 and r.json()["submissions"] == []
    for seed in (1, 2):
        rollout_id, frame_ids = world.rollout(run_id, "crowd", n=5, seed=seed)
        a = _take(world, crowd)
        unsure = {frame_ids[0]} if seed == 2 else set()
        url = f"/api/v1/assignments/{a['assignment_id']}/labels"
        assert world.client.post(url, json=_body(frame_ids, unsure), headers=crowd).is_success
    world.rollout(run_id, "crowd", n=5, seed=3)
    a = _take(world, other)
    ids = [f["frame_id"] for f in a["frames"]]
    world.client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels", json=labels_body(ids), headers=other
    )

    me = world.client.get("/api/v1/me/submissions", headers=crowd).json()
    assert me["rollouts"] == 2 and me["labels"] == 9 and me["unsure"] == 1
    with world.db.session(write=False) as s:
        from backend.db.models import Person

        pid = s.scalar(select(Person.id).where(Person.username == me["username"]))
        ledger = s.scalar(select(func.sum(CostEntry.amount)).where(CostEntry.person_id == pid))
    assert me["earned"] == pytest.approx(ledger)
    assert [row["labels"] for row in me["submissions"]] == [4, 5]  # newest first
    assert me["submissions"][0]["unsure"] == 1
    assert me["submissions"][0]["run_id"] == run_id
    assert world.client.get("/api/v1/me/submissions").status_code == 401
    assert world.client.get("/api/v1/me/submissions?limit=0", headers=crowd).status_code == 422


def test_with_require_tutorial_work_waits_for_every_practice_frame(world):
    from backend.db import known_answers as ka

    world.settings.require_tutorial = True
    run_id = world.run()
    world.rollout(run_id, "crowd", n=3)
    crowd = world.user("crowd")
    r = world.client.post("/api/v1/assignments", headers=crowd)
    assert r.status_code == 403
    assert "finish the tutorial first" in r.json()["detail"]
    # One practice frame with a made-up answer (the simulated expert's planning is not the point
    # here, and slow).
    frame = rendered_frames(5, 1)[0]
    with world.db.session() as s:
        ka.add_known_answers(s, world.store, [ka.GeneratedFrame(frame, [0.0] * 4, 5)])
    practice = world.client.get("/api/v1/tutorial/practice", headers=crowd).json()["items"]
    assert len(practice) == 1
    r = world.client.post("/api/v1/assignments", headers=crowd)
    assert r.status_code == 403 and "0 of 1" in r.json()["detail"]
    answer = world.client.post(
        f"/api/v1/tutorial/practice/{practice[0]['id']}/answer",
        json={"control": [0.0, 0.0, 0.0, 0.0]},
        headers=crowd,
    )
    assert answer.status_code == 200, answer.text
    assert world.client.post("/api/v1/assignments", headers=crowd).status_code == 201
    me = world.client.get("/api/v1/me/submissions", headers=crowd).json()
    assert me["tutorial"] == {"answered": 1, "total": 1, "finished": True}
    # Admins are never held back.
    world.rollout(run_id, "crowd", n=3, seed=4)
    admin = world.user("admin")
    r = world.client.post("/api/v1/assignments", params={"tier": "crowd"}, headers=admin)
    assert r.status_code == 201
