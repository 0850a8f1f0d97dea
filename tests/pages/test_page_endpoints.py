"""The pages' routes and JSON endpoints over HTTP, in-process: sign-in and its CSRF, redirects,
roles, the world description, the virtual robot, practice answers, lease renewal, the dashboard."""

from __future__ import annotations

import re

import pytest
from pages_support import PASSWORD, build_known_answers, frames, person, queued_rollout, token

from backend.db.labelling import record_programmatic_labels
from backend.db.rollouts import create_rollout
from backend.sim import camera, limits


def sign_in(client, username: str, next_path: str = "") -> None:
    page = client.get("/login")
    csrf = re.search(r'name="csrf_token" value="([0-9a-f]+)"', page.text).group(1)
    r = client.post(
        "/login",
        data={"username": username, "password": PASSWORD, "csrf_token": csrf, "next": next_path},
        follow_redirects=False,
    )
    assert r.status_code == 303, r.text
    return r


def page_csrf(client, path: str = "/") -> str:
    return re.search(r'name="csrf-token" content="([0-9a-f]+)"', client.get(path).text).group(1)


def test_pages_redirect_to_sign_in_and_back_only_to_this_site(app_client):
    db = app_client.app_state.db
    person(db, "amy", "crowd")
    r = app_client.get("/tutorial", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/login?next=/tutorial"
    assert sign_in(app_client, "amy", "/tutorial").headers["location"] == "/tutorial"
    app_client.cookies.clear()
    for evil in ("//evil.example/x", "https://evil.example", "/\\evil.example"):
        assert sign_in(app_client, "amy", evil).headers["location"] == "/"
        app_client.cookies.clear()


def test_pages_send_a_strict_content_security_policy(app_client):
    r = app_client.get("/login")
    assert "script-src 'self'" in r.headers["content-security-policy"]
    assert "frame-ancestors 'none'" in r.headers["content-security-policy"]
    assert r.headers["cache-control"] == "no-store"


def test_sign_out_needs_the_session_csrf_token(app_client):
    person(app_client.app_state.db, "bo", "crowd")
    sign_in(app_client, "bo")
    assert app_client.post("/logout", data={"csrf_token": "x" * 64}).status_code == 403
    assert app_client.get("/api/v1/me").status_code == 200
    r = app_client.post(
        "/logout", data={"csrf_token": page_csrf(app_client)}, follow_redirects=False
    )
    assert r.status_code == 303 and r.headers["location"] == "/login?notice=signed-out"
    assert app_client.get("/api/v1/me").status_code == 401


def test_roles_decide_the_pages_and_the_dashboard_api(app_client):
    db = app_client.app_state.db
    person(db, "cy", "crowd")
    person(db, "ad", "admin")
    crowd, admin = token(app_client, "cy"), token(app_client, "ad")
    assert app_client.get("/api/v1/admin/overview", headers=crowd).status_code == 403
    assert app_client.get("/api/v1/admin/overview").status_code == 401
    assert app_client.get("/api/v1/admin/overview", headers=admin).status_code == 200
    assert (
        app_client.get("/api/v1/admin/runs/999/score-vs-cost.svg", headers=admin).status_code == 404
    )
    sign_in(app_client, "ad")
    assert app_client.get("/label").status_code == 403  # admins name a tier through the API
    assert app_client.get("/admin").status_code == 200


def test_the_world_description_is_the_simulators(app_client):
    person(app_client.app_state.db, "dee", "crowd")
    assert app_client.get("/api/v1/world").status_code == 401
    world = app_client.get("/api/v1/world", headers=token(app_client, "dee")).json()
    assert world["step_bounds"] == limits.STEP_BOUNDS.tolist()
    assert world["joint_limits"] == limits.JOINT_LIMITS.tolist()
    assert world["control_names"] == list(limits.CONTROL_NAMES)
    assert world["geometry"] == camera.geometry_description()


def test_the_virtual_robot_moves_through_the_simulator(app_client):
    person(app_client.app_state.db, "eve", "crowd")
    auth = token(app_client, "eve")
    step = "/api/v1/tutorial/sim/step"
    assert app_client.post(step, json={"control": [0, 0, 0, 0]}, headers=auth).status_code == 404
    start = app_client.post("/api/v1/tutorial/sim/reset", json={"seed": 5}, headers=auth).json()
    assert (
        start["simulated"]
        and start["step"] == 0
        and start["image_url"].startswith("data:image/png")
    )
    again = app_client.post("/api/v1/tutorial/sim/reset", json={"seed": 5}, headers=auth).json()
    assert again["image_url"] == start["image_url"]  # same seed, same scene
    bad = app_client.post(step, json={"control": [0, 0.02, 0, 0]}, headers=auth)
    assert bad.status_code == 422 and "extension" in bad.text
    moved = app_client.post(step, json={"control": [0.1, 0.01, 0, 0]}, headers=auth).json()
    assert moved["step"] == 1
    assert moved["state"]["rotation"] == pytest.approx(start["state"]["rotation"] + 0.1)
    assert moved["state"]["extension"] == pytest.approx(start["state"]["extension"] + 0.01)
    for _ in range(limits.T - 1):
        last = app_client.post(step, json={"control": [0, 0, 0, 0]}, headers=auth)
    assert last.json()["done"] is True
    over = app_client.post(step, json={"control": [0, 0, 0, 0]}, headers=auth)
    assert over.status_code == 409 and "start over" in over.json()["detail"]


def test_practice_answers_are_judged_and_bad_ones_refused(app_client):
    state = app_client.app_state
    answers = build_known_answers(state.db, state.frame_store, n=2)
    person(state.db, "fay", "crowd")
    auth = token(app_client, "fay")
    practice = app_client.get("/api/v1/tutorial/practice", headers=auth).json()
    assert practice["simulated"] and practice["source"] == "sim_expert"
    assert [i["id"] for i in practice["items"]] == [a.id for a in answers]
    url = f"/api/v1/tutorial/practice/{answers[0].id}/answer"
    right = app_client.post(url, json={"control": answers[0].expert_control}, headers=auth).json()
    assert right["agrees"] and right["message"] == "Agreed with the simulated expert."
    wrong = app_client.post(url, json={"control": [-0.2, -0.01, 0, 0]}, headers=auth).json()
    assert not wrong["agrees"] and wrong["message"].startswith("Not quite")
    assert app_client.post(url, json={"control": [9, 0, 0, 0]}, headers=auth).status_code == 422
    unknown = app_client.post(
        "/api/v1/tutorial/practice/999/answer", json={"control": [0] * 4}, headers=auth
    )
    assert unknown.status_code == 404


def test_a_lease_is_renewed_only_by_its_holder_while_it_lasts(app_client):
    state = app_client.app_state
    person(state.db, "gus", "crowd")
    person(state.db, "hal", "crowd")
    queued_rollout(state.db, state.frame_store, n=3)
    gus, hal = token(app_client, "gus"), token(app_client, "hal")
    a = app_client.post("/api/v1/assignments", headers=gus).json()
    url = f"/api/v1/assignments/{a['assignment_id']}/renew"
    renewed = app_client.post(url, headers=gus)
    assert renewed.status_code == 200 and renewed.json()["expires_at"] >= a["expires_at"]
    assert app_client.post(url, headers=hal).status_code == 409
    assert app_client.post("/api/v1/assignments/nope/renew", headers=gus).status_code == 404
    labels = [{"frame_id": f["frame_id"], "control": f["policy_control"]} for f in a["frames"]]
    app_client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels", json={"labels": labels}, headers=gus
    )
    done = app_client.post(url, headers=gus)
    assert done.status_code == 409 and "submitted" in done.json()["detail"]


def test_the_overview_is_derived_from_the_ledger(app_client):
    state = app_client.app_state
    person(state.db, "ida", "admin")
    run_id = queued_rollout(state.db, state.frame_store, n=4)
    with state.db.session() as s:
        from backend.db.models import Run

        s.get(Run, run_id).tiers = [
            {"tier": "analytical", "demos": 3},
            {"tier": "crowd", "demos": 5},
        ]
    with state.db.session() as s:
        rollout = create_rollout(
            s, run_id, 0, None, frames(4), state.frame_store, tier="analytical"
        )
        record_programmatic_labels(s, run_id, rollout.id, "analytical", [[0, 0, 0, 0]] * 4, "k1")
    auth = token(app_client, "ida")
    overview = app_client.get("/api/v1/admin/overview", headers=auth).json()
    (row,) = [r for r in overview["runs"] if r["id"] == run_id]
    assert row["labels"] == 4 and row["cost"] == pytest.approx(4 * 0.01 / limits.T)
    assert overview["totals"]["cost"] == pytest.approx(row["cost"])
    assert [t["tier"] for t in overview["by_tier"]] == ["analytical"]
    svg = app_client.get(row["score_plot_url"], headers=auth)
    assert svg.status_code == 200 and svg.headers["content-type"] == "image/svg+xml"
    assert b"<svg" in svg.content
    for key in ("cost_over_time", "labels_by_tier"):
        assert app_client.get(overview["plots"][key], headers=auth).status_code == 200
    # The stamp changes when the ledger does, so the page swaps plots only then.
    with state.db.session() as s:
        rollout = create_rollout(
            s, run_id, 0, None, frames(4, 1), state.frame_store, tier="analytical"
        )
        record_programmatic_labels(s, run_id, rollout.id, "analytical", [[0, 0, 0, 0]] * 4, "k2")
    later = app_client.get("/api/v1/admin/overview", headers=auth).json()
    assert later["version"] != overview["version"]
    assert later["plots"]["cost_over_time"] != overview["plots"]["cost_over_time"]


def test_repeated_wrong_passwords_on_the_form_are_locked_out(app_client):
    person(app_client.app_state.db, "jo", "crowd")

    def attempt(password: str):
        page = app_client.get("/login")
        csrf = re.search(r'name="csrf_token" value="([0-9a-f]+)"', page.text).group(1)
        form = {"username": "jo", "password": password, "csrf_token": csrf}
        return app_client.post("/login", data=form, follow_redirects=False)

    limit = app_client.app_state.settings.login_max_failures
    for _ in range(limit):
        r = attempt("wrong-password")
        assert r.status_code == 401 and "do not match" in r.text
    locked = attempt(PASSWORD)  # even the right password waits out the lockout
    assert locked.status_code == 429 and "Too many failed sign-ins" in locked.text
    empty = attempt("")
    assert empty.status_code == 422


def test_renewals_stop_after_the_longest_hold(app_client):
    from datetime import timedelta

    from backend.api.routers.lease import MAX_HOLD_LEASES, renew_assignment
    from backend.db.errors import Conflict
    from backend.db.models import Assignment

    state = app_client.app_state
    worker = person(state.db, "kim", "crowd")
    queued_rollout(state.db, state.frame_store, n=2)
    a = app_client.post("/api/v1/assignments", headers=token(app_client, "kim")).json()
    lease = 60.0
    with state.db.session() as s:
        row = s.get(Assignment, a["assignment_id"])
        row.created_at -= timedelta(seconds=MAX_HOLD_LEASES * lease - 30)
        renewed = renew_assignment(s, row.id, worker, lease)
        # Renewed only up to the longest hold, not a whole lease further.
        assert renewed.expires_at == row.created_at + timedelta(seconds=MAX_HOLD_LEASES * lease)
    with state.db.session() as s:
        s.get(Assignment, a["assignment_id"]).created_at -= timedelta(seconds=60)
        with pytest.raises(Conflict, match="longest a lease is renewed"):
            renew_assignment(s, a["assignment_id"], worker, lease)


def test_the_known_answer_frames_run_is_not_listed_among_the_runs(app_client):
    state = app_client.app_state
    build_known_answers(state.db, state.frame_store, n=2)
    run_id = queued_rollout(state.db, state.frame_store)
    person(state.db, "gil", "admin")
    runs = app_client.get("/api/v1/runs", headers=token(app_client, "gil")).json()
    assert [r["id"] for r in runs] == [run_id]
