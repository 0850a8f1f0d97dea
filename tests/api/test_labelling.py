"""Assignments and label submissions through HTTP: leases, roles, idempotency, all-or-nothing."""

from __future__ import annotations

import math
from datetime import timedelta

import pytest
from api_support import labels_body, rendered_frames
from sqlalchemy import func, select, text

from backend.api.schemas import AssignmentOut
from backend.db.base import utcnow
from backend.db.models import Assignment, CostEntry, Label, LabelTask
from backend.sim.limits import STEP_BOUNDS


def _count(db, model) -> int:
    with db.session(write=False) as session:
        return session.scalar(select(func.count()).select_from(model))


def _take(world, headers, **params) -> dict:
    r = world.client.post("/api/v1/assignments", headers=headers, params=params)
    assert r.status_code == 201, r.text
    return r.json()


def _submit(world, headers, assignment: dict, body: dict | None = None):
    body = body or labels_body([f["frame_id"] for f in assignment["frames"]])
    return world.client.post(
        f"/api/v1/assignments/{assignment['assignment_id']}/labels", json=body, headers=headers
    )


def test_an_assignment_carries_the_rollout_frames_in_order(world):
    run_id = world.run()
    rollout_id, frame_ids = world.rollout(run_id, "crowd")
    crowd = world.user("crowd")
    a = _take(world, crowd)
    assert a["run_id"] == run_id and a["rollout_id"] == rollout_id and a["tier"] == "crowd"
    assert a["expires_at"].endswith("Z")
    assert [f["frame_id"] for f in a["frames"]] == frame_ids
    assert [f["t"] for f in a["frames"]] == list(range(100))
    first = a["frames"][0]
    assert first["image_url"] == f"/api/v1/frames/{frame_ids[0]}.png"
    assert set(first["state"]) == {"rotation", "extension", "gripper", "turntable"}
    assert len(first["policy_control"]) == 4
    # The hand-built JSON of the hot path is exactly the documented model.
    AssignmentOut.model_validate(a)


def test_an_assignment_hands_out_exactly_the_stored_states_and_policy_controls(world):
    run_id = world.run()
    world.rollout(run_id, "crowd", seed=3)
    a = _take(world, world.user("crowd"))
    stored = rendered_frames(3)
    names = ("rotation", "extension", "gripper", "turntable")
    for frame, expected in zip(a["frames"], stored, strict=True):
        assert [frame["state"][k] for k in names] == pytest.approx(list(expected.state), abs=1e-12)
        assert frame["policy_control"] == pytest.approx(list(expected.policy_control), abs=1e-12)


def test_no_work_is_204_and_tiers_do_not_mix(world):
    run_id = world.run()
    crowd, expert = world.user("crowd"), world.user("expert")
    assert world.client.post("/api/v1/assignments", headers=crowd).status_code == 204
    world.rollout(run_id, "crowd")
    assert world.client.post("/api/v1/assignments", headers=expert).status_code == 204
    assert _take(world, crowd)["tier"] == "crowd"
    # The only crowd roll-out is leased: no second one for anybody.
    assert world.client.post("/api/v1/assignments", headers=world.user("crowd")).status_code == 204


def test_roles_decide_the_tier(world):
    run_id = world.run()
    world.rollout(run_id, "expert")
    crowd, admin = world.user("crowd"), world.user("admin")
    r = world.client.post("/api/v1/assignments", headers=crowd, params={"tier": "expert"})
    assert r.status_code == 403
    r = world.client.post("/api/v1/assignments", headers=admin)
    assert r.status_code == 422 and "tier" in r.json()["detail"]
    assert _take(world, admin, tier="expert")["tier"] == "expert"
    assert world.client.post("/api/v1/assignments").status_code == 401


def test_submission_stores_every_label_and_charges_the_tier_cost(world):
    run_id = world.run()
    _, frame_ids = world.rollout(run_id, "expert")
    expert = world.user("expert")
    a = _take(world, expert)
    r = _submit(world, expert, a)
    assert r.status_code == 201
    assert r.json() == {
        "assignment_id": a["assignment_id"],
        "labels": 100,
        "cost": pytest.approx(1.0),
    }
    assert _count(world.db, Label) == 100
    costs = world.client.get(f"/api/v1/runs/{run_id}/costs", headers=world.user("admin")).json()
    assert costs["by_tier"]["expert"] == {"labels": 100, "demos": 1, "cost": pytest.approx(1.0)}
    assert costs["total"] == pytest.approx(1.0)


def test_the_run_can_override_a_tier_cost(world):
    run_id = world.run(tiers=[{"tier": "crowd", "demos": 5, "cost_per_demo": 0.25}])
    world.rollout(run_id, "crowd")
    crowd = world.user("crowd")
    assert _submit(world, crowd, _take(world, crowd)).json()["cost"] == pytest.approx(0.25)


def test_double_submit_answers_200_the_same_and_charges_once(world):
    run_id = world.run()
    world.rollout(run_id, "crowd")
    crowd = world.user("crowd")
    a = _take(world, crowd)
    first = _submit(world, crowd, a)
    second = _submit(world, crowd, a)
    assert (first.status_code, second.status_code) == (201, 200)
    assert first.json() == second.json()
    # The same labels in another order are the same submission.
    reordered = labels_body([f["frame_id"] for f in reversed(a["frames"])])
    assert _submit(world, crowd, a, reordered).status_code == 200
    assert _count(world.db, Label) == 100
    assert _count(world.db, CostEntry) == 1


def test_a_retry_that_writes_zero_as_minus_zero_is_the_same_submission(world):
    # A browser sends -0 as 0; a script retrying the same labels may send -0.0.
    run_id = world.run()
    world.rollout(run_id, "crowd")
    crowd = world.user("crowd")
    a = _take(world, crowd)
    frame_ids = [f["frame_id"] for f in a["frames"]]
    first = labels_body(frame_ids, [0.05, 0.0, 0.0, 0.0])
    assert _submit(world, crowd, a, first).status_code == 201
    retry = labels_body(frame_ids, [0.05, -0.0, -0.0, -0.0])
    assert _submit(world, crowd, a, retry).status_code == 200
    assert _count(world.db, CostEntry) == 1


def test_a_different_second_submission_is_409_and_changes_nothing(world):
    run_id = world.run()
    world.rollout(run_id, "crowd")
    crowd = world.user("crowd")
    a = _take(world, crowd)
    assert _submit(world, crowd, a).status_code == 201
    other = labels_body([f["frame_id"] for f in a["frames"]], [0.0, 0.0, 0.0, 0.0])
    r = _submit(world, crowd, a, other)
    assert r.status_code == 409
    with world.db.session(write=False) as session:
        controls = {tuple(c) for c in session.scalars(select(Label.control))}
    assert controls == {(0.05, 0.005, 0.0, 0.0)}


def test_someone_elses_assignment_is_409(world):
    run_id = world.run()
    world.rollout(run_id, "crowd")
    owner, other = world.user("crowd"), world.user("crowd")
    a = _take(world, owner)
    r = _submit(world, other, a)
    assert r.status_code == 409 and "someone else" in r.json()["detail"]
    assert (
        world.client.get(f"/api/v1/assignments/{a['assignment_id']}", headers=other).status_code
        == 403
    )
    assert (
        world.client.get(f"/api/v1/assignments/{a['assignment_id']}", headers=owner).status_code
        == 200
    )
    assert _count(world.db, Label) == 0


def test_unknown_assignments_are_404(world):
    crowd = world.user("crowd")
    for assignment_id in ("00000000-0000-0000-0000-000000000000", "not-a-uuid", "x" * 60):
        r = world.client.post(
            f"/api/v1/assignments/{assignment_id}/labels", json=labels_body([1]), headers=crowd
        )
        assert r.status_code == 404, assignment_id
        assert (
            world.client.get(f"/api/v1/assignments/{assignment_id}", headers=crowd).status_code
            == 404
        )


def _expire(db, assignment_id: str) -> None:
    """Move an assignment's lease into the past, as if its time had run out."""
    past = utcnow() - timedelta(seconds=1)
    with db.session() as session:
        a = session.get(Assignment, assignment_id)
        a.expires_at = past
        session.get(LabelTask, a.task_id).lease_expires_at = past


def test_an_expired_assignment_goes_back_to_the_queue_and_cannot_be_submitted(world):
    run_id = world.run()
    rollout_id, _ = world.rollout(run_id, "crowd")
    slow, quick = world.user("crowd"), world.user("crowd")
    a = _take(world, slow)
    assert world.client.post("/api/v1/assignments", headers=quick).status_code == 204
    _expire(world.db, a["assignment_id"])
    b = _take(world, quick)
    assert b["rollout_id"] == rollout_id and b["assignment_id"] != a["assignment_id"]
    late = _submit(world, slow, a)
    assert late.status_code == 409 and "expired" in late.json()["detail"]
    assert _submit(world, quick, b).status_code == 201
    with world.db.session(write=False) as session:
        assert session.get(Assignment, a["assignment_id"]).status == "expired"
    assert _count(world.db, CostEntry) == 1


def test_an_expired_lease_nobody_took_still_refuses_the_late_submission(world):
    run_id = world.run()
    world.rollout(run_id, "crowd")
    crowd = world.user("crowd")
    a = _take(world, crowd)
    _expire(world.db, a["assignment_id"])
    assert _submit(world, crowd, a).status_code == 409
    assert _count(world.db, Label) == 0


@pytest.mark.parametrize(
    ("control", "component"),
    [
        ([STEP_BOUNDS[0] * 1.01, 0, 0, 0], "rotation"),
        ([0, -0.0101, 0, 0], "extension"),
        ([0, 0, 0.006, 0], "gripper"),
        ([0, 0, 0, -1.0], "turntable"),
    ],
)
def test_out_of_bounds_labels_are_422_naming_the_component_and_store_nothing(
    world, control, component
):
    run_id = world.run()
    world.rollout(run_id, "crowd")
    crowd = world.user("crowd")
    a = _take(world, crowd)
    body = labels_body([f["frame_id"] for f in a["frames"]])
    body["labels"][57]["control"] = control  # far into the body: nothing before it may stick
    r = _submit(world, crowd, a, body)
    assert r.status_code == 422
    [error] = r.json()["detail"]
    assert error["loc"] == ["body", "labels", 57, "control"]
    assert component in error["msg"]
    assert _count(world.db, Label) == 0 and _count(world.db, CostEntry) == 0
    assert _submit(world, crowd, a).status_code == 201  # the assignment is still open


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_nan_and_infinite_labels_are_422(world, literal):
    run_id = world.run()
    world.rollout(run_id, "crowd")
    crowd = world.user("crowd")
    a = _take(world, crowd)
    frame = a["frames"][0]["frame_id"]
    raw = f'{{"labels": [{{"frame_id": {frame}, "control": [0, {literal}, 0, 0]}}]}}'
    r = world.client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels",
        content=raw,
        headers={**crowd, "Content-Type": "application/json"},
    )
    assert r.status_code == 422
    assert "extension" in r.json()["detail"][0]["msg"]


@pytest.mark.parametrize("length", [0, 3, 5])
def test_controls_of_the_wrong_length_are_422(world, length):
    run_id = world.run()
    world.rollout(run_id, "crowd")
    crowd = world.user("crowd")
    a = _take(world, crowd)
    body = labels_body([f["frame_id"] for f in a["frames"]])
    body["labels"][3]["control"] = [0.0] * length
    r = _submit(world, crowd, a, body)
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "labels", 3, "control"]


def test_labels_must_cover_exactly_the_rollout_frames(world):
    run_id = world.run()
    world.rollout(run_id, "crowd")
    _, foreign_frames = world.rollout(run_id, None, seed=1)
    crowd = world.user("crowd")
    a = _take(world, crowd)
    ids = [f["frame_id"] for f in a["frames"]]
    missing = _submit(world, crowd, a, labels_body(ids[:-2]))
    assert missing.status_code == 422 and "2 missing" in missing.json()["detail"][0]["msg"]
    twice = _submit(world, crowd, a, labels_body(ids + ids[:1]))
    assert twice.status_code == 422 and "twice" in twice.json()["detail"][0]["msg"]
    foreign = _submit(world, crowd, a, labels_body(ids[:-1] + foreign_frames[:1]))
    assert foreign.status_code == 422
    assert _count(world.db, Label) == 0


def test_a_submission_that_fails_halfway_stores_nothing(world, backend):
    """The database refuses the ledger row after the labels were inserted: all is rolled back."""
    run_id = world.run()
    world.rollout(run_id, "crowd")
    crowd = world.user("crowd")
    a = _take(world, crowd)
    # A trigger that fails the transaction on the last statement of the submission.
    with world.db.session() as session:
        if backend == "postgres":
            session.execute(
                text(
                    "CREATE FUNCTION fail_task() RETURNS trigger LANGUAGE plpgsql AS "
                    "$$ BEGIN RAISE EXCEPTION 'injected failure'; END $$"
                )
            )
            session.execute(
                text(
                    "CREATE TRIGGER fail_task BEFORE UPDATE ON rollouts "
                    "FOR EACH ROW EXECUTE FUNCTION fail_task()"
                )
            )
        else:
            session.execute(
                text(
                    "CREATE TRIGGER fail_task BEFORE UPDATE ON rollouts "
                    "BEGIN SELECT RAISE(ABORT, 'injected failure'); END"
                )
            )
    from fastapi.testclient import TestClient

    with TestClient(world.client.app, raise_server_exceptions=False) as client:
        r = client.post(
            f"/api/v1/assignments/{a['assignment_id']}/labels",
            json=labels_body([f["frame_id"] for f in a["frames"]]),
            headers=crowd,
        )
    assert r.status_code == 500 and r.json() == {"detail": "internal server error"}
    assert _count(world.db, Label) == 0
    assert _count(world.db, CostEntry) == 0
    with world.db.session(write=False) as session:
        assert session.get(Assignment, a["assignment_id"]).status == "active"
    with world.db.session() as session:
        session.execute(
            text("DROP TRIGGER fail_task" + (" ON rollouts" if backend == "postgres" else ""))
        )
    assert _submit(world, crowd, a).status_code == 201


def test_frames_are_served_as_immutable_pngs_to_any_role(world):
    run_id = world.run()
    _, frame_ids = world.rollout(run_id, "crowd")
    for role in ("crowd", "expert", "admin"):
        headers = world.user(role)
        r = world.client.get(f"/api/v1/frames/{frame_ids[0]}.png", headers=headers)
        assert r.status_code == 200
        assert r.headers["content-type"] == "image/png"
        assert r.headers["cache-control"] == "public, max-age=31536000, immutable"
        assert r.content[:8] == b"\x89PNG\r\n\x1a\n"
        etag = r.headers["etag"]
        again = world.client.get(
            f"/api/v1/frames/{frame_ids[0]}.png", headers={**headers, "If-None-Match": etag}
        )
        assert again.status_code == 304 and again.headers["etag"] == etag
    assert world.client.get(f"/api/v1/frames/{frame_ids[0]}.png").status_code == 401
    assert world.client.get("/api/v1/frames/999999.png", headers=headers).status_code == 404


def test_the_png_is_the_stored_frame(world):
    import cv2
    import numpy as np
    from api_support import rendered_frames

    run_id = world.run()
    _, frame_ids = world.rollout(run_id, "crowd")
    r = world.client.get(f"/api/v1/frames/{frame_ids[5]}.png", headers=world.user("crowd"))
    image = cv2.cvtColor(
        cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB
    )
    assert np.array_equal(image, rendered_frames(0, 100)[5].image)


def test_runs_that_are_not_active_hand_out_no_work(world):
    from backend.db.runs import update_run_state

    run_id = world.run()
    world.rollout(run_id, "crowd")
    with world.db.session() as session:
        update_run_state(session, run_id, status="paused")
    assert world.client.post("/api/v1/assignments", headers=world.user("crowd")).status_code == 204
    with world.db.session() as session:
        update_run_state(session, run_id, status="waiting_for_labels")
    assert world.client.post("/api/v1/assignments", headers=world.user("crowd")).status_code == 201


def test_costs_of_many_submissions_add_up(world):
    run_id = world.run()
    for seed in range(3):
        world.rollout(run_id, "crowd", n=10, seed=seed)
    crowd = world.user("crowd")
    for _ in range(3):
        assert _submit(world, crowd, _take(world, crowd)).status_code == 201
    costs = world.client.get(f"/api/v1/runs/{run_id}/costs", headers=world.user("admin")).json()
    assert costs["by_tier"]["crowd"]["labels"] == 30
    assert costs["by_tier"]["crowd"]["demos"] == 3
    assert math.isclose(costs["by_tier"]["crowd"]["cost"], 3 * 10 * 0.1 / 100)
