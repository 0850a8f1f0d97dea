"""Every endpoint of API.md, for every role and for no token; bodies too large; odd requests."""

from __future__ import annotations

import pytest
from api_support import labels_body

ROLES = ("anonymous", "crowd", "expert", "admin")


@pytest.fixture
def setup(world):
    """A run with a policy and a queued crowd and expert roll-out; headers for every role."""
    run_id = world.run()
    world.rollout(run_id, "crowd", n=5)
    world.rollout(run_id, "expert", n=5, seed=1)
    world.policy_version(run_id)
    headers = {"anonymous": {}, **{r: world.user(r) for r in ("crowd", "expert", "admin")}}
    return run_id, headers


# (method, path, body or None, expected status per role: anonymous, crowd, expert, admin)
def _matrix(run_id: int) -> list[tuple[str, str, dict | None, tuple[int, int, int, int]]]:
    run = f"/api/v1/runs/{run_id}"
    new_run = {"name": "r", "tiers": [{"tier": "crowd", "demos": 1}]}
    return [
        ("GET", "/api/v1/me", None, (401, 200, 200, 200)),
        ("GET", "/api/v1/users", None, (401, 403, 403, 200)),
        ("POST", "/api/v1/runs", new_run, (401, 403, 403, 201)),
        ("GET", "/api/v1/runs", None, (401, 200, 200, 200)),
        ("GET", run, None, (401, 200, 200, 200)),
        ("GET", f"{run}/costs", None, (401, 403, 403, 200)),
        ("GET", f"{run}/scores", None, (401, 403, 403, 200)),
        ("GET", f"{run}/dataset", None, (401, 403, 403, 200)),
        ("GET", f"{run}/dataset?format=npz", None, (401, 403, 403, 200)),
        ("GET", f"{run}/policies/1", None, (401, 403, 403, 200)),
        ("GET", "/api/v1/frames/1.png", None, (401, 200, 200, 200)),
    ]


@pytest.mark.parametrize("role_index", range(len(ROLES)), ids=ROLES)
def test_every_endpoint_enforces_its_roles(world, setup, role_index):
    run_id, headers = setup
    role = ROLES[role_index]
    for method, path, body, expected in _matrix(run_id):
        r = world.client.request(method, path, json=body, headers=headers[role])
        assert r.status_code == expected[role_index], (role, method, path, r.text[:200])
        if r.status_code >= 400:
            assert "detail" in r.json()


def test_users_post_is_admin_only(world, setup):
    _, headers = setup
    body = {"username": "someone", "password": "long enough", "role": "crowd"}
    statuses = [
        world.client.post("/api/v1/users", json=body, headers=headers[r]).status_code for r in ROLES
    ]
    assert statuses == [401, 403, 403, 201]


def test_assignments_by_role(world, setup):
    _, headers = setup
    assert world.client.post("/api/v1/assignments").status_code == 401
    crowd = world.client.post("/api/v1/assignments", headers=headers["crowd"]).json()
    expert = world.client.post("/api/v1/assignments", headers=headers["expert"]).json()
    assert (crowd["tier"], expert["tier"]) == ("crowd", "expert")
    for role, a in (("crowd", crowd), ("expert", expert)):
        url = f"/api/v1/assignments/{a['assignment_id']}/labels"
        body = labels_body([f["frame_id"] for f in a["frames"]])
        assert world.client.post(url, json=body).status_code == 401
        assert world.client.post(url, json=body, headers=headers["admin"]).status_code == 409
        assert world.client.post(url, json=body, headers=headers[role]).status_code == 201


def test_a_body_over_the_limit_is_413(world, setup):
    _, headers = setup
    big = b'{"name": "' + b"x" * 2_000_000 + b'"}'
    r = world.client.post(
        "/api/v1/runs",
        content=big,
        headers={**headers["admin"], "Content-Type": "application/json"},
    )
    assert r.status_code == 413 and "larger than" in r.json()["detail"]

    def chunks():  # no Content-Length: counted while it streams in
        for _ in range(40):
            yield b"x" * 65536

    r = world.client.post(
        "/api/v1/runs",
        content=chunks(),
        headers={**headers["admin"], "Content-Type": "application/json"},
    )
    assert r.status_code == 413


@pytest.mark.parametrize(
    ("method", "path", "content", "content_type"),
    [
        ("POST", "/api/v1/runs", b"{not json", "application/json"),
        ("POST", "/api/v1/runs", b"[]", "application/json"),
        ("POST", "/api/v1/runs", b"\xff\xfe", "application/json"),
        ("POST", "/api/v1/runs", b"name=x", "application/x-www-form-urlencoded"),
        (
            "POST",
            "/api/v1/auth/token",
            b"username=%00&password=%00",
            "application/x-www-form-urlencoded",
        ),
        ("POST", "/api/v1/auth/token", b"--x\r\nbroken", "multipart/form-data; boundary=x"),
        ("GET", "/api/v1/runs/99999999999999999999", None, None),
        ("GET", "/api/v1/runs/-1", None, None),
        ("GET", "/api/v1/frames/abc.png", None, None),
        ("GET", "/api/v1/assignments/%00", None, None),
        ("DELETE", "/api/v1/runs", None, None),
        ("GET", "/api/v1/nowhere", None, None),
    ],
)
def test_malformed_requests_get_json_errors_not_500(
    world, setup, method, path, content, content_type
):
    _, headers = setup
    h = dict(headers["admin"])
    if content_type:
        h["Content-Type"] = content_type
    r = world.client.request(method, path, content=content, headers=h)
    assert 400 <= r.status_code < 500, (r.status_code, r.text[:200])
    assert "detail" in r.json()
