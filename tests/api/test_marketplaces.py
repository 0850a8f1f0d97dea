"""Crowd marketplaces through HTTP (issue 14, build 2): the labelling page opened by MTurk's
ExternalQuestion and by Prolific's study URL signs the worker in as a crowd person bound to their
marketplace id, MTurk's preview leases nothing, bad links are refused with a page that says why,
and the work is handed back (MTurk's form fields, Prolific's completion URL). SQLite and
PostgreSQL."""

from __future__ import annotations

import re
from urllib.parse import urlencode

import pytest
from api_support import PASSWORD
from database_support import cheap_settings
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from backend.api.app import create_app
from backend.db.marketplaces import set_completion_code
from backend.db.models import Assignment, MarketplaceSession, MarketplaceWorker, Person

WORKER = "A1B2C3D4E5F6G7"
HIT = "3AQN9REUTFGXCRWFMO4I1FQYKVYYDT"
ASSIGNMENT = "3IO1LGZLK9WROAXCHZWRWLI6WUA689"
SANDBOX = "https://workersandbox.mturk.com"
PID, STUDY, SESSION = (
    "5e1e6c4f0b8b8a0001a3a5b1",
    "60ffe5c8371090c7041d43f8",
    "60ff44a1d00991f1dfe405d9",
)


def mturk_link(run_id: int, **changes: str | None) -> str:
    params = {
        "run": str(run_id),
        "assignmentId": ASSIGNMENT,
        "hitId": HIT,
        "turkSubmitTo": SANDBOX,
        "workerId": WORKER,
    }
    params.update(changes)
    return "/label?" + urlencode({k: v for k, v in params.items() if v is not None})


def prolific_link(run_id: int, **changes: str | None) -> str:
    params = {"run": str(run_id), "PROLIFIC_PID": PID, "STUDY_ID": STUDY, "SESSION_ID": SESSION}
    params.update(changes)
    return "/label?" + urlencode({k: v for k, v in params.items() if v is not None})


def csrf_of(html: str) -> str:
    return re.search(r'name="csrf-token" content="([^"]*)"', html).group(1)


def session_id_of(html: str) -> int:
    return int(re.search(r'data-marketplace-session="(\d+)"', html).group(1))


def counts(world) -> tuple[int, int, int]:
    """(people, marketplace sessions, assignments)."""
    with world.db.session(write=False) as s:
        return (
            s.scalar(select(func.count()).select_from(Person)),
            s.scalar(select(func.count()).select_from(MarketplaceSession)),
            s.scalar(select(func.count()).select_from(Assignment)),
        )


def open_page(client: TestClient, link: str) -> tuple[int, str]:
    r = client.get(link)
    assert r.status_code == 200, r.text
    return session_id_of(r.text), csrf_of(r.text)


def label_all(client: TestClient, session_id: int, csrf: str) -> dict:
    """Lease the session's roll-out, label every frame; the lease's JSON."""
    headers = {"X-CSRF-Token": csrf}
    r = client.post(f"/api/v1/marketplace/sessions/{session_id}/assignment", headers=headers)
    assert r.status_code == 201, r.text
    lease = r.json()
    body = {
        "labels": [
            {"frame_id": f["frame_id"], "control": [0.01, 0.002, 0.0, 0.0]} for f in lease["frames"]
        ]
    }
    r = client.post(
        f"/api/v1/assignments/{lease['assignment_id']}/labels", json=body, headers=headers
    )
    assert r.status_code == 201, r.text
    return lease


def test_an_mturk_worker_is_signed_in_as_one_crowd_person_and_hands_the_work_back(world):
    run_id = world.run()
    world.rollout(run_id, "crowd", n=5)
    client = world.client
    r = client.get(mturk_link(run_id))
    assert r.status_code == 200, r.text
    csp = r.headers["content-security-policy"]
    assert "frame-ancestors https://www.mturk.com https://workersandbox.mturk.com" in csp
    assert f"form-action 'self' {SANDBOX}" in csp
    assert f'action="{SANDBOX}/mturk/externalSubmit"' in r.text
    assert f'name="assignmentId" value="{ASSIGNMENT}"' in r.text
    assert "Sign out" not in r.text  # signed in by the link only: no navigation, no sign-out
    assert counts(world)[1:] == (1, 0)  # a session, and nothing leased by opening the page
    me = client.get("/api/v1/me").json()
    assert (me["username"], me["role"]) == (f"mturk.{WORKER}", "crowd")
    session_id, csrf = session_id_of(r.text), csrf_of(r.text)

    # Too early: nothing submitted yet.
    early = client.post(
        f"/api/v1/marketplace/sessions/{session_id}/complete", headers={"X-CSRF-Token": csrf}
    )
    assert early.status_code == 409
    lease = label_all(client, session_id, csrf)
    done = client.post(
        f"/api/v1/marketplace/sessions/{session_id}/complete", headers={"X-CSRF-Token": csrf}
    )
    assert done.status_code == 200, done.text
    out = done.json()
    assert out["action"] == f"{SANDBOX}/mturk/externalSubmit"
    assert list(out["fields"])[0] == "assignmentId"
    assert out["fields"]["assignmentId"] == ASSIGNMENT
    assert out["fields"]["ladderAssignment"] == lease["assignment_id"]
    assert out["fields"]["labels"] == "5" and len(out["fields"]["receipt"]) == 20
    again = client.post(
        f"/api/v1/marketplace/sessions/{session_id}/complete", headers={"X-CSRF-Token": csrf}
    )
    assert again.json() == out  # a retry: the same answer
    # One roll-out per MTurk assignment: no second lease for this session.
    more = client.post(
        f"/api/v1/marketplace/sessions/{session_id}/assignment", headers={"X-CSRF-Token": csrf}
    )
    assert more.status_code == 409

    # The same worker again (a reload, another HIT): the same account, no password.
    client.cookies.clear()
    reload = client.get(mturk_link(run_id))
    assert 'data-marketplace-done="1"' in reload.text
    other_hit = client.get(mturk_link(run_id, assignmentId="3XYZ", hitId="3HITTWO"))
    assert other_hit.status_code == 200
    with world.db.session(write=False) as s:
        workers = s.scalars(select(MarketplaceWorker)).all()
        assert [(w.marketplace, w.worker_id) for w in workers] == [("mturk", WORKER)]
        assert s.scalar(select(func.count()).select_from(MarketplaceSession)) == 2
    # No password signs that account in.
    r = client.post(
        "/api/v1/auth/token", data={"username": f"mturk.{WORKER}", "password": PASSWORD}
    )
    assert r.status_code == 401


def test_mturk_preview_shows_the_task_and_signs_in_and_leases_nothing(world):
    run_id = world.run()
    world.rollout(run_id, "crowd", n=5)
    before = counts(world)
    r = world.client.get(
        mturk_link(run_id, assignmentId="ASSIGNMENT_ID_NOT_AVAILABLE", workerId=None)
    )
    assert r.status_code == 200, r.text
    assert "preview" in r.text and "Accept the HIT" in r.text
    assert 'id="instructions"' in r.text
    assert "set-cookie" not in r.headers
    assert "frame-ancestors https://www.mturk.com" in r.headers["content-security-policy"]
    assert counts(world) == before
    assert world.client.get("/api/v1/me").status_code == 401


@pytest.mark.parametrize(
    ("link", "reason"),
    [
        (lambda run: mturk_link(run, workerId=None), "missing workerId"),
        (lambda run: mturk_link(run, workerId="a1b2c3"), "is not an MTurk worker id"),
        (lambda run: mturk_link(run, workerId="A1<script>"), "is not an MTurk worker id"),
        (lambda run: mturk_link(run, assignmentId="3io1-lower"), "is not an MTurk assignment id"),
        (lambda run: mturk_link(run, hitId=None), "missing hitId"),
        (lambda run: mturk_link(run, turkSubmitTo=None), "missing turkSubmitTo"),
        (lambda run: mturk_link(run, turkSubmitTo="https://evil.example"), "not one of MTurk's"),
        (
            lambda run: mturk_link(run, turkSubmitTo="https://www.mturk.com.evil.example"),
            "not one of MTurk's",
        ),
        (
            lambda run: mturk_link(run, turkSubmitTo="https://www.mturk.com/elsewhere"),
            "not one of MTurk's",
        ),
        (lambda run: mturk_link(run, turkSubmitTo="http://127.0.0.1:9"), "not one of MTurk's"),
        (lambda run: mturk_link(run, run=None), "names no run"),
        (lambda run: mturk_link(run, run="1; drop"), "names no run"),
        (lambda run: mturk_link(run + 1000), "there is no run"),
        (lambda run: mturk_link(run) + "&workerId=A9OTHER", "more than once"),
        (lambda run: prolific_link(run, PROLIFIC_PID="not-hex-at-all-000000000"), "participant"),
        (lambda run: prolific_link(run, SESSION_ID=None), "missing SESSION_ID"),
        (lambda run: prolific_link(run, STUDY_ID=STUDY.upper()), "is not a Prolific study id"),
        (lambda run: prolific_link(run), "no Prolific completion code"),
    ],
)
def test_a_bad_marketplace_link_gets_a_page_that_says_why_and_leases_nothing(world, link, reason):
    run_id = world.run()
    world.rollout(run_id, "crowd", n=5)
    before = counts(world)
    r = world.client.get(link(run_id))
    assert r.status_code == 400
    assert "This link cannot be used" in r.text
    assert reason in r.text.replace("&#39;", "'")
    assert "<script>" not in r.text.split("</header>")[-1]  # what it says is escaped
    assert "set-cookie" not in r.headers
    assert counts(world) == before


def test_a_run_without_a_crowd_tier_is_refused(world):
    run_id = world.run(tiers=[{"tier": "analytical", "demos": 5}, {"tier": "expert", "demos": 5}])
    r = world.client.get(mturk_link(run_id))
    assert r.status_code == 400 and "takes no crowd labels" in r.text


def test_an_mturk_assignment_id_opened_for_another_run_is_refused(world):
    first, second = world.run(), world.run()
    assert world.client.get(mturk_link(first)).status_code == 200
    r = world.client.get(mturk_link(second))
    assert r.status_code == 400 and "the link was changed" in r.text


def test_an_assignment_id_mturk_hands_to_another_worker_is_another_session(world):
    run_id = world.run()
    assert world.client.get(mturk_link(run_id)).status_code == 200
    world.client.cookies.clear()
    assert world.client.get(mturk_link(run_id, workerId="A2OTHERWORKER")).status_code == 200
    with world.db.session(write=False) as s:
        rows = s.scalars(select(MarketplaceSession).order_by(MarketplaceSession.id)).all()
        assert [r.external_id for r in rows] == [ASSIGNMENT, ASSIGNMENT]
        assert rows[0].person_id != rows[1].person_id


def test_a_local_stand_in_of_mturk_is_allowed_only_by_the_setting(db_url, tmp_path):
    standin = "http://127.0.0.1:8999"
    settings = cheap_settings(tmp_path / "data", db_url, mturk_submit_origins=standin + "/")
    app = create_app(settings)
    try:
        with TestClient(app) as client:
            from api_support import World

            world = World(client, app.state.db, app.state.frame_store, settings)
            run_id = world.run()
            r = client.get(mturk_link(run_id, turkSubmitTo=standin))
            assert r.status_code == 200, r.text
            csp = r.headers["content-security-policy"]
            assert (
                f"form-action 'self' {standin}" in csp
                and standin in csp.split("frame-ancestors")[1]
            )
            assert f'action="{standin}/mturk/externalSubmit"' in r.text
            other = client.get(mturk_link(run_id, turkSubmitTo="http://127.0.0.1:9000"))
            assert other.status_code == 400
    finally:
        app.state.db.dispose()


def test_a_prolific_participant_is_sent_to_the_runs_completion_code(db_url, tmp_path):
    settings = cheap_settings(tmp_path / "data", db_url, prolific_completion_code="GLOBAL1")
    app = create_app(settings)
    try:
        with TestClient(app) as client:
            from api_support import World

            world = World(client, app.state.db, app.state.frame_store, settings)
            run_id = world.run()
            world.rollout(run_id, "crowd", n=4)
            r = client.get(prolific_link(run_id))
            assert r.status_code == 200, r.text
            assert "frame-ancestors 'none'" in r.headers["content-security-policy"]
            assert client.get("/api/v1/me").json()["username"] == f"prolific.{PID}"
            session_id, csrf = session_id_of(r.text), csrf_of(r.text)
            label_all(client, session_id, csrf)
            url = f"/api/v1/marketplace/sessions/{session_id}/complete"
            done = client.post(url, headers={"X-CSRF-Token": csrf}).json()
            assert done["redirect"] == "https://app.prolific.com/submissions/complete?cc=GLOBAL1"
            assert done["marketplace"] == "prolific" and done["external_id"] == SESSION
            with world.db.session() as s:
                set_completion_code(s, run_id, "C0DE4RUN")
            done = client.post(url, headers={"X-CSRF-Token": csrf}).json()
            assert done["redirect"].endswith("?cc=C0DE4RUN")
    finally:
        app.state.db.dispose()


def test_someone_elses_marketplace_session_is_not_found(world):
    run_id = world.run()
    r = world.client.get(mturk_link(run_id))
    session_id = session_id_of(r.text)
    world.client.cookies.clear()
    headers = world.user("crowd")
    for action in ("assignment", "complete"):
        r = world.client.post(
            f"/api/v1/marketplace/sessions/{session_id}/{action}", headers=headers
        )
        assert r.status_code == 404, r.text
    expert = world.user("expert")
    r = world.client.post(f"/api/v1/marketplace/sessions/{session_id}/complete", headers=expert)
    assert r.status_code == 403
