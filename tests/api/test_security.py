"""Security (issue 12, build 4), on SQLite and PostgreSQL: CSRF on every state-changing request a
cookie signs in, escaping of everything people type on every page that shows it, path traversal
on frame, policy and file URLs, and body limits. The operations and pages are read from the app
(its OpenAPI document and its route table), so a new endpoint or form is covered without editing
this file. The authorisation matrix is test_authorisation_matrix.py.
"""

from __future__ import annotations

import re
from typing import Any

import pytest
from api_support import labels_body
from fastapi import routing
from starlette.responses import Response

from backend.api.security import (
    CSRF_HEADER,
    SAFE_METHODS,
    SESSION_COOKIE,
    Principal,
    issue_session_cookie,
)
from backend.db.models import (
    Assignment,
    CostEntry,
    Label,
    Person,
    PolicyVersion,
    RevokedToken,
    Run,
)
from backend.db.people import get_person_by_username

# What a person may type, meant to run as script wherever it is shown unescaped: in text, in a
# double- or single-quoted attribute, and inside a <script> element.
XSS = "<script>alert(1)</script>\"'><img src=x onerror=alert(2)>"
RAW = ("<script>alert(1)", "<img src=x", "\"'>")
# Traversal in the forms that slip past one decoding or one filter: / and \ encoded once and
# twice, overlong UTF-8, "....//" that becomes "../" once "../" is cut out, a NUL byte.
TRAVERSALS = (
    "../../../../etc/passwd",
    "..%2f..%2f..%2f..%2fetc%2fpasswd",
    "%2e%2e%2f%2e%2e%2f%2e%2e%2fetc%2fpasswd",
    "..%252f..%252f..%252fetc%252fpasswd",
    "%252e%252e%252f%252e%252e%252fetc%252fpasswd",
    "..%5c..%5c..%5cetc%5cpasswd",
    "%c0%ae%c0%ae%c0%af%c0%ae%c0%ae%c0%afetc%c0%afpasswd",
    "....//....//....//etc/passwd",
    "..%2f..%2f..%2fsecret_key",
    "%2fetc%2fpasswd",
    "1%00.png",
)
# URL templates whose last part names a file: {} is replaced by each traversal.
FILE_URLS = (
    "/api/v1/frames/{}.png",
    "/api/v1/frames/{}",
    "/api/v1/runs/1/policies/{}",
    "/api/v1/runs/{}/policies/1",
    "/admin/rollouts/{}.gif",
    "/static/{}",
    "/static/js/{}",
    "/docs-assets/{}",
)


def _cookie_sign_in(world, username: str) -> str:
    """Sign `username` in on world.client by the session cookie alone; its CSRF token."""
    with world.db.session() as session:
        person = get_person_by_username(session, username)
        principal = Principal(person.id, person.username, person.role)
    response = Response()
    csrf = issue_session_cookie(world.settings, response, principal)
    token = response.headers["set-cookie"].split(";", 1)[0].split("=", 1)[1]
    world.client.cookies.set(SESSION_COOKIE, token)
    return csrf


def _state(world) -> dict[str, Any]:
    """What a refused request must leave as it was."""
    with world.db.session(write=False) as s:
        counts = {
            m.__tablename__: s.query(m).count()
            for m in (Person, Run, Label, CostEntry, Assignment, PolicyVersion, RevokedToken)
        }
        counts["runs"] = sorted((r.id, r.name, r.status, r.budget) for r in s.query(Run))
        counts["people"] = sorted(
            (p.username, p.role, p.disabled, p.password_hash) for p in s.query(Person)
        )
    return counts


@pytest.fixture
def site(world):
    """A run with a policy, labelled work and an open crowd assignment; an admin (bearer
    headers) and a crowd worker; ids to fill path parameters."""
    run_id = world.run()
    world.rollout(run_id, "crowd", n=5)
    world.rollout(run_id, "crowd", n=5, seed=1)
    world.policy_version(run_id)
    crowd = world.user("crowd", "carla")
    taken = world.client.post("/api/v1/assignments", headers=crowd).json()
    frame_ids = [f["frame_id"] for f in taken["frames"]]
    url = f"/api/v1/assignments/{taken['assignment_id']}/labels"
    assert world.client.post(url, json=labels_body(frame_ids), headers=crowd).status_code == 201
    open_one = world.client.post("/api/v1/assignments", headers=crowd).json()
    admin = world.user("admin", "root")
    with world.db.session(write=False) as s:
        label_id = s.query(Label.id).order_by(Label.id).first()[0]
        rollout_id = s.query(Assignment.rollout_id).first()[0]
    ids = {
        "run_id": run_id,
        "frame_id": frame_ids[0],
        "policy_version": 1,
        "username": "carla",
        "practice_id": 1,
        "assignment_id": open_one["assignment_id"],
        "label_id": label_id,
        "rollout_id": rollout_id,
    }
    return {"admin": admin, "crowd": crowd, "ids": ids}


def _fill(path: str, ids: dict[str, Any]) -> str:
    return re.sub(r"\{(\w+)\}", lambda m: str(ids.get(m[1], 1)), path)


def _openapi_operations(app) -> list[tuple[str, str, dict]]:
    return [
        (method.upper(), path, spec)
        for path, items in app.openapi()["paths"].items()
        for method, spec in items.items()
    ]


def _page_routes(app, method: str) -> list[str]:
    """The paths of the pages' routes (not the /api/v1 ones) that answer `method`."""
    paths = []
    for context in routing.iter_route_contexts(app.routes):
        path = context.path_format or ""
        methods = getattr(context.route, "methods", None) or ()
        wanted = not path.startswith("/api/") and path not in ("/openapi.json", "/docs", "/metrics")
        if method in methods and wanted:
            paths.append(path)
    return paths


# --- CSRF ----------------------------------------------------------------------------------------


def test_every_state_changing_api_call_a_cookie_signs_in_needs_the_csrf_header(world, site):
    """A cross-site page can make the browser send the session cookie, never the header."""
    csrf = _cookie_sign_in(world, "root")
    ops = [op for op in _openapi_operations(world.client.app) if op[0] not in SAFE_METHODS]
    assert len(ops) >= 15
    before = _state(world)
    for method, path, spec in ops:
        if not spec.get("security"):
            continue  # signing in itself: the token endpoint takes a password, not a cookie
        url = _fill(path, site["ids"])
        for headers in ({}, {CSRF_HEADER: "0" * 64}, {CSRF_HEADER: csrf + "0"}):
            r = world.client.request(method, url, json={}, headers=headers)
            assert r.status_code == 403 and "CSRF" in r.json()["detail"], (method, url, r.text)
    assert _state(world) == before
    # ...and the same cookie with its token is signed in (an admin: 422 for the empty body).
    r = world.client.post("/api/v1/runs", json={}, headers={CSRF_HEADER: csrf})
    assert r.status_code == 422


def test_every_page_form_needs_its_csrf_token(world, site):
    csrf = _cookie_sign_in(world, "root")
    paths = _page_routes(world.client.app, "POST")
    assert {"/login", "/logout", "/admin/people", "/admin/runs"} <= set(paths)
    before = _state(world)
    form = {"username": "mallory", "password": "long enough pw", "role": "admin", "name": "x",
            "disabled": "true", "decision": "rejected", "budget": "0"}  # fmt: skip
    for path in paths:
        url = _fill(path, site["ids"])
        for token in (None, "0" * 64, csrf + "0"):
            data = form if token is None else {**form, "csrf_token": token}
            r = world.client.post(url, data=data, follow_redirects=False)
            assert r.status_code == 403, (url, token, r.status_code, r.text[:200])
    assert _state(world) == before
    # A request from another site's form carries no header either: the cookie alone is refused.
    r = world.client.post(
        "/api/v1/assignments", headers={"Origin": "https://evil.example"}, json={}
    )
    assert r.status_code == 403


# --- escaping ------------------------------------------------------------------------------------


def test_what_people_type_is_escaped_on_every_page_that_shows_it(world, site):
    admin, ids = site["admin"], site["ids"]
    run = world.client.post(
        "/api/v1/runs",
        json={"name": XSS, "tiers": [{"tier": "crowd", "demos": 1}]},
        headers=admin,
    )
    assert run.status_code == 201, run.text
    ids = {**ids, "run_id": run.json()["id"]}
    # A crowd worker labels in that run: the pages a worker opens show it too.
    world.rollout(ids["run_id"], "crowd", n=5, seed=2)
    worker = world.user("crowd", "xss-worker")
    taken = world.client.post("/api/v1/assignments", headers=worker).json()
    assert taken["run_id"] == ids["run_id"]
    body = labels_body([f["frame_id"] for f in taken["frames"]])
    url = f"/api/v1/assignments/{taken['assignment_id']}/labels"
    assert world.client.post(url, json=body, headers=worker).status_code == 201
    _cookie_sign_in(world, "xss-worker")
    for path in _page_routes(world.client.app, "GET"):
        if "{" not in path:
            _assert_escaped(world.client.get(path).text, f"{path} as a crowd worker")
    world.client.cookies.clear()
    # Names are letters, digits and _.@- only: markup cannot be a username at all.
    for name in (XSS, "<b>", 'a"b', "a'b", "a b"):
        body = {"username": name, "password": "long enough pw", "role": "crowd"}
        assert world.client.post("/api/v1/users", json=body, headers=admin).status_code == 422
    world.client.cookies.clear()
    # Typed into a page's fields and echoed back (a failed sign-in, a filter, a bad form).
    assert world.client.post("/login", data={"username": XSS, "password": "x"}).status_code in (
        401,
        403,
    )
    login = world.client.get("/login", params={"next": XSS, "notice": XSS})
    _assert_escaped(login.text, "/login?next=...")
    _cookie_sign_in(world, "root")
    csrf = re.search(r'name="csrf-token" content="([0-9a-f]*)"', world.client.get("/").text)[1]
    typed = [
        ("/admin/review", {"labeller": XSS, "show": XSS, "run": XSS}),
        ("/admin/people", {"done": XSS, "notice": XSS}),
    ]
    posted = [
        ("/admin/people", {"username": XSS, "password": XSS, "role": XSS}),
        ("/admin/runs", {"name": XSS, "strategy": XSS, "budget": XSS, "epsilon": XSS}),
        (f"/admin/runs/{ids['run_id']}/budget", {"budget": XSS}),
        (f"/admin/review/{ids['label_id']}", {"decision": XSS, "back_to": XSS}),
    ]
    for path, data in posted:
        r = world.client.post(path, data={"csrf_token": csrf, **data}, follow_redirects=True)
        assert r.status_code < 500, (path, r.status_code)
        _assert_escaped(r.text, f"POST {path}")
    for path, params in typed:
        r = world.client.get(path, params=params)
        assert r.status_code < 500, (path, r.status_code)
        _assert_escaped(r.text, f"{path}?{params}")
    # Every page an admin can open, with the run's name in it wherever it is shown.
    shown = []
    for path in _page_routes(world.client.app, "GET") + [
        "/api/v1/admin/overview",
        f"/api/v1/admin/runs/{ids['run_id']}/score-vs-cost.svg",
        f"/api/v1/admin/runs/{ids['run_id']}/cost-over-time.svg",
        "/api/v1/admin/cost-over-time.svg",
        "/api/v1/admin/labels.svg",
    ]:
        if "{" in path and not re.search(r"\{(run_id|rollout_id|label_id)\}", path):
            continue
        url = _fill(path, ids)
        r = world.client.get(url)
        if r.headers.get("content-type", "").startswith("application/json"):
            continue  # JSON is data: the pages' scripts put it into the page as text
        if r.status_code == 200 and "&lt;script&gt;alert(1)" in r.text:
            shown.append(url)
        _assert_escaped(r.text, url)
    assert f"/admin/runs/{ids['run_id']}" in shown and "/admin/review" in shown, shown


def _assert_escaped(html: str, where: str) -> None:
    for raw in RAW:
        assert raw not in html, f"{where} shows {raw!r} unescaped"


def test_the_pages_scripts_never_write_markup_from_data():
    """The pages' JavaScript puts data into the page as text (textContent, attributes), never
    as markup, so JSON the API returns (run names, usernames) cannot become script."""
    from api_support import REPO

    scripts = sorted((REPO / "frontend" / "static" / "js").rglob("*.js"))
    assert scripts
    for script in scripts:
        text = script.read_text()
        for sink in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval("):
            assert sink not in text, f"{script.name} uses {sink}"


# --- path traversal ------------------------------------------------------------------------------


@pytest.mark.parametrize("template", FILE_URLS)
def test_no_file_url_reaches_a_file_outside_its_store(world, site, template):
    (world.settings.data_dir / "secret_key").write_text("s" * 40)
    headers = site["admin"]
    for traversal in TRAVERSALS:
        url = template.format(traversal)
        r = world.client.get(url, headers=headers)
        assert r.status_code in (404, 422), (url, r.status_code, r.text[:200])
        assert b"root:" not in r.content and b"s" * 40 not in r.content, url
        assert r.headers["content-type"].startswith("application/json"), (url, r.headers)


# --- body limits ---------------------------------------------------------------------------------


def test_an_oversized_body_is_413_everywhere_and_changes_nothing(world, site):
    limit = world.settings.max_body_bytes
    big = b'{"name": "' + b"x" * (limit + 1) + b'"}'
    before = _state(world)
    admin, crowd, ids = site["admin"], site["crowd"], site["ids"]
    targets = [
        (method, _fill(path, ids))
        for method, path, spec in _openapi_operations(world.client.app)
        if "requestBody" in spec
    ] + [("POST", _fill(path, ids)) for path in _page_routes(world.client.app, "POST")]
    assert len(targets) >= 15
    for method, url in targets:
        for headers in (admin, crowd, {}):
            r = world.client.request(
                method, url, content=big, headers={**headers, "Content-Type": "application/json"}
            )
            assert r.status_code == 413, (method, url, r.status_code, r.text[:200])
            assert "larger than" in r.json()["detail"]
    # The assignment's own submission, too large: refused, and it is still open to submit.
    url = f"/api/v1/assignments/{ids['assignment_id']}/labels"
    frames = world.client.get(f"/api/v1/assignments/{ids['assignment_id']}", headers=crowd)
    frame_ids = [f["frame_id"] for f in frames.json()["frames"]]
    body = labels_body(frame_ids)
    body["padding"] = "x" * limit
    assert world.client.post(url, json=body, headers=crowd).status_code == 413
    assert _state(world) == before
    assert world.client.post(url, json=labels_body(frame_ids), headers=crowd).status_code == 201


def test_the_body_limit_is_a_setting(db_url, tmp_path):
    from database_support import cheap_settings
    from fastapi.testclient import TestClient

    from backend.api.app import create_app

    app = create_app(cheap_settings(tmp_path / "data", db_url, max_body_bytes=100))
    try:
        with TestClient(app) as client:
            small = client.post("/api/v1/auth/token", data={"username": "a", "password": "b"})
            assert small.status_code == 401
            large = client.post("/api/v1/auth/token", data={"username": "a" * 100, "password": "b"})
            assert large.status_code == 413
    finally:
        app.state.db.dispose()


# --- odd identifiers -----------------------------------------------------------------------------

ODD_ASSIGNMENT_IDS = ("%00", "%00%C2%A2%10%1E", "x", "'%20OR%201=1%20--", "0" * 64)


def test_an_assignment_id_that_is_no_uuid_is_404_on_every_operation_that_takes_one(world, site):
    """Found by benchmarks/fuzz_api.py: a NUL byte in the id of a label submission reached
    PostgreSQL (which refuses NUL in text) before the id was checked, and answered 500."""
    crowd, ids = site["crowd"], site["ids"]
    ops = [
        (method, path)
        for method, path, _ in _openapi_operations(world.client.app)
        if "{assignment_id}" in path
    ]
    assert len(ops) >= 5
    before = _state(world)
    for method, path in ops:
        for odd in ODD_ASSIGNMENT_IDS:
            url = _fill(path, {**ids, "assignment_id": odd})
            r = world.client.request(
                method, url, json=labels_body([ids["frame_id"]]), headers=crowd
            )
            assert r.status_code in (404, 422), (method, url, r.status_code, r.text[:200])
    assert _state(world) == before
