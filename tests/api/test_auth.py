"""Sign-in, tokens, the session cookie with its CSRF check, login throttling, accounts."""

from __future__ import annotations

import time

import jwt
import pytest
from api_support import PASSWORD
from database_support import cheap_settings
from fastapi.testclient import TestClient

from backend.api.app import create_app
from backend.api.security import (
    CSRF_HEADER,
    SESSION_COOKIE,
    Principal,
    csrf_token_for,
    issue_session_cookie,
)
from backend.db.people import create_person


def test_token_then_me_names_the_caller_and_role(world):
    headers = world.user("expert", "erin")
    r = world.client.get("/api/v1/me", headers=headers)
    assert r.status_code == 200
    assert r.json() == {"username": "erin", "role": "expert", "tier": "expert"}


def test_token_response_is_oauth2_bearer(world):
    world.user("crowd", "carl")
    r = world.client.post("/api/v1/auth/token", data={"username": "carl", "password": PASSWORD})
    body = r.json()
    assert r.status_code == 200
    assert body["token_type"] == "bearer"
    assert body["expires_in"] == 3600
    claims = jwt.decode(body["access_token"], options={"verify_signature": False})
    assert claims["role"] == "crowd" and claims["exp"] > time.time()


@pytest.mark.parametrize(
    ("username", "password"),
    [("carl", "wrong password"), ("nobody", PASSWORD), ("bad\x00name", PASSWORD), ("", "")],
)
def test_wrong_credentials_are_401(world, username, password):
    world.user("crowd", "carl")
    r = world.client.post("/api/v1/auth/token", data={"username": username, "password": password})
    assert r.status_code in (401, 422)
    assert "detail" in r.json()


def test_no_token_or_a_bad_one_is_401_everywhere(client):
    for headers in ({}, {"Authorization": "Bearer not-a-token"}, {"Authorization": "Basic eDp5"}):
        r = client.get("/api/v1/me", headers=headers)
        assert r.status_code == 401
        assert r.headers["www-authenticate"] == "Bearer"
        assert "detail" in r.json()


def test_a_token_signed_with_another_key_is_refused(world):
    world.user("crowd", "carl")
    forged = jwt.encode(
        {"sub": "1", "role": "admin", "exp": int(time.time()) + 60}, "x" * 40, algorithm="HS256"
    )
    r = world.client.get("/api/v1/me", headers={"Authorization": f"Bearer {forged}"})
    assert r.status_code == 401


def test_tokens_expire(db_url, tmp_path):
    settings = cheap_settings(tmp_path / "data", db_url, access_token_minutes=1 / 60)  # 1 s
    app = create_app(settings)
    try:
        with TestClient(app) as client:
            with app.state.db.session() as session:
                create_person(session, "carl", PASSWORD, "crowd", settings)
            token = client.post(
                "/api/v1/auth/token", data={"username": "carl", "password": PASSWORD}
            ).json()["access_token"]
            headers = {"Authorization": f"Bearer {token}"}
            assert client.get("/api/v1/me", headers=headers).status_code == 200
            time.sleep(2.1)
            r = client.get("/api/v1/me", headers=headers)
            assert r.status_code == 401
            assert "expired" in r.json()["detail"]
    finally:
        app.state.db.dispose()


def test_repeated_failed_logins_lock_the_name_out_even_for_the_right_password(db_url, tmp_path):
    settings = cheap_settings(
        tmp_path / "data", db_url, login_max_failures=3, login_lockout_seconds=1.5
    )
    app = create_app(settings)
    try:
        with TestClient(app) as client:
            with app.state.db.session() as session:
                create_person(session, "carl", PASSWORD, "crowd", settings)
            wrong = {"username": "carl", "password": "not the password"}
            right = {"username": "carl", "password": PASSWORD}
            assert [
                client.post("/api/v1/auth/token", data=wrong).status_code for _ in range(3)
            ] == [401] * 3
            locked = client.post("/api/v1/auth/token", data=right)
            assert locked.status_code == 429
            assert int(locked.headers["retry-after"]) >= 1
            # Another name from the same address is not affected.
            with app.state.db.session() as session:
                create_person(session, "dora", PASSWORD, "crowd", settings)
            other = client.post(
                "/api/v1/auth/token", data={"username": "dora", "password": PASSWORD}
            )
            assert other.status_code == 200
            time.sleep(1.6)
            assert client.post("/api/v1/auth/token", data=right).status_code == 200
    finally:
        app.state.db.dispose()


def _cookie_client(world, role: str) -> tuple[TestClient, str]:
    """A client signed in by the browser session cookie only; returns it and its CSRF token."""
    world.user(role, f"{role}-browser")
    with world.db.session() as session:
        from backend.db.people import get_person_by_username

        person = get_person_by_username(session, f"{role}-browser")
        principal = Principal(person.id, person.username, person.role)

    from starlette.responses import Response

    response = Response()
    csrf = issue_session_cookie(world.settings, response, principal)
    cookie = response.headers["set-cookie"]
    assert SESSION_COOKIE in cookie and "HttpOnly" in cookie and "SameSite=lax" in cookie
    token = cookie.split(";", 1)[0].split("=", 1)[1]
    assert csrf == csrf_token_for(world.settings, token)
    world.client.cookies.set(SESSION_COOKIE, token)
    return world.client, csrf


def test_session_cookie_signs_in_for_reads(world):
    client, _ = _cookie_client(world, "crowd")
    r = client.get("/api/v1/me")
    assert r.status_code == 200
    assert r.json()["username"] == "crowd-browser"


def test_cookie_requests_that_change_state_need_the_csrf_header(world):
    client, csrf = _cookie_client(world, "crowd")
    refused = client.post("/api/v1/assignments")
    assert refused.status_code == 403
    assert "CSRF" in refused.json()["detail"]
    wrong = client.post("/api/v1/assignments", headers={CSRF_HEADER: "0" * 64})
    assert wrong.status_code == 403
    allowed = client.post("/api/v1/assignments", headers={CSRF_HEADER: csrf})
    assert allowed.status_code == 204  # signed in, allowed, and simply no work yet


def test_admin_creates_users_and_names_are_unique(world):
    admin = world.user("admin")
    body = {"username": "newbie", "password": "long enough", "role": "crowd"}
    r = world.client.post("/api/v1/users", json=body, headers=admin)
    assert r.status_code == 201
    assert r.json() == {"username": "newbie", "role": "crowd", "tier": "crowd"}
    again = world.client.post("/api/v1/users", json=body, headers=admin)
    assert again.status_code == 409
    assert "taken" in again.json()["detail"]
    assert world.login("newbie", "long enough")
    names = [u["username"] for u in world.client.get("/api/v1/users", headers=admin).json()]
    assert "newbie" in names


@pytest.mark.parametrize("role", ["crowd", "expert"])
def test_only_admins_manage_users(world, role):
    headers = world.user(role)
    body = {"username": "sneaky", "password": "long enough", "role": "admin"}
    assert world.client.post("/api/v1/users", json=body, headers=headers).status_code == 403
    assert world.client.get("/api/v1/users", headers=headers).status_code == 403
    assert world.client.post("/api/v1/users", json=body).status_code == 401


@pytest.mark.parametrize(
    "body",
    [
        {"username": "x", "password": "short", "role": "crowd"},
        {"username": "x", "password": "long enough", "role": "boss"},
        {"username": "has space", "password": "long enough", "role": "crowd"},
        {"username": "x", "password": "long enough"},
        {"username": "x", "password": "long enough", "role": "crowd", "extra": 1},
    ],
)
def test_bad_new_accounts_are_422(world, body):
    admin = world.user("admin")
    r = world.client.post("/api/v1/users", json=body, headers=admin)
    assert r.status_code == 422
    assert isinstance(r.json()["detail"], list)


def test_passwords_are_stored_as_argon2id_hashes(world):
    world.user("crowd", "carl")
    with world.db.session(write=False) as session:
        from backend.db.people import get_person_by_username

        stored = get_person_by_username(session, "carl").password_hash
    assert stored.startswith("$argon2id$")
    assert PASSWORD not in stored
