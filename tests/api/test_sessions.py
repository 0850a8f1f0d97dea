"""Revocable sessions (issue 12, item 4): sign-out, disabled accounts, password changes, each
acting at once in every server process; usernames unique without regard to case."""

from __future__ import annotations

import os
import subprocess

import pytest
from api_support import PASSWORD, REPO, World
from fastapi.testclient import TestClient
from sqlalchemy import text

from backend.api.app import create_app
from backend.api.security import CSRF_HEADER, SESSION_COOKIE, csrf_token_for
from backend.db.migrate import alembic_config, upgrade
from backend.db.people import create_person
from backend.db.session import Database

NEW_PASSWORD = "another long passphrase"


@pytest.fixture
def other(settings):
    """A second server process's app on the same database (its own caches, its own pool)."""
    app = create_app(settings)
    with TestClient(app) as client:
        yield client
    app.state.db.dispose()


def _token(headers: dict[str, str]) -> str:
    return headers["Authorization"].removeprefix("Bearer ")


def test_logout_refuses_that_token_at_once_in_every_process(world: World, other):
    crowd = world.user("crowd", "carol")
    second = world.login("carol")  # another device's session of the same person
    assert other.get("/api/v1/me", headers=crowd).status_code == 200
    r = world.client.post("/api/v1/auth/logout", headers=crowd)
    assert r.status_code == 204, r.text
    for client in (world.client, other):
        refused = client.get("/api/v1/me", headers=crowd)
        assert refused.status_code == 401, refused.text
        assert "signed out" in refused.json()["detail"]
        assert client.post("/api/v1/assignments", headers=crowd).status_code == 401
    assert other.get("/api/v1/me", headers=second).status_code == 200


def test_logout_by_page_session_needs_csrf_and_ends_the_cookie(world: World, settings, other):
    token = _token(world.user("crowd", "cody"))
    for client in (world.client, other):
        client.cookies.set(SESSION_COOKIE, token)
    assert world.client.get("/api/v1/me").status_code == 200
    assert world.client.post("/api/v1/auth/logout").status_code == 403  # no CSRF token
    r = world.client.post(
        "/api/v1/auth/logout", headers={CSRF_HEADER: csrf_token_for(settings, token)}
    )
    assert r.status_code == 204, r.text
    assert SESSION_COOKIE in r.headers.get("set-cookie", "")  # the browser drops it
    assert other.get("/api/v1/me").status_code == 401
    # The pages refuse the old cookie too: back to sign-in.
    page = other.get("/", follow_redirects=False)
    assert page.status_code == 303 and page.headers["location"].startswith("/login")


def test_the_pages_sign_out_revokes_the_session_not_only_the_cookie(world: World, settings, other):
    token = _token(world.user("crowd", "cleo"))
    for client in (world.client, other):
        client.cookies.set(SESSION_COOKIE, token)
    assert other.get("/api/v1/me").status_code == 200
    refused = world.client.post("/logout", data={}, follow_redirects=False)
    assert refused.status_code == 403  # no CSRF token: still signed in
    assert world.client.get("/api/v1/me").status_code == 200
    r = world.client.post(
        "/logout", data={"csrf_token": csrf_token_for(settings, token)}, follow_redirects=False
    )
    assert r.status_code == 303 and r.headers["location"] == "/login?notice=signed-out"
    # A copy of the old cookie (another tab, another process) no longer signs anyone in.
    for client in (world.client, other):
        client.cookies.set(SESSION_COOKIE, token)
        me = client.get("/api/v1/me")
        assert me.status_code == 401 and "signed out" in me.json()["detail"]
        page = client.get("/label", follow_redirects=False)
        assert page.status_code == 303 and page.headers["location"].startswith("/login")
        client.cookies.clear()
        # Nor does the same token as a bearer.
        bearer = client.get("/api/v1/me", headers={"Authorization": f"Bearer {token}"})
        assert bearer.status_code == 401
    # Signing out again with the dead cookie is harmless.
    world.client.cookies.set(SESSION_COOKIE, token)
    again = world.client.post(
        "/logout", data={"csrf_token": csrf_token_for(settings, token)}, follow_redirects=False
    )
    assert again.status_code == 303


def test_disabling_refuses_tokens_and_sign_in_at_once_and_enabling_needs_a_new_sign_in(
    world: World, other
):
    admin = world.user("admin")
    crowd = world.user("crowd", "dora")
    assert other.get("/api/v1/me", headers=crowd).status_code == 200
    r = world.client.patch("/api/v1/users/dora", json={"disabled": True}, headers=admin)
    assert r.status_code == 200, r.text
    assert r.json()["disabled"] is True and r.json()["username"] == "dora"
    for client in (world.client, other):
        refused = client.get("/api/v1/me", headers=crowd)
        assert refused.status_code == 401 and "disabled" in refused.json()["detail"]
    login = world.client.post("/api/v1/auth/token", data={"username": "dora", "password": PASSWORD})
    assert login.status_code == 401
    listed = {u["username"]: u for u in world.client.get("/api/v1/users", headers=admin).json()}
    assert listed["dora"]["disabled"] is True and listed["dora"]["role"] == "crowd"
    assert all(set(u) >= {"username", "role", "disabled"} for u in listed.values())

    r = world.client.patch("/api/v1/users/dora", json={"disabled": False}, headers=admin)
    assert r.status_code == 200 and r.json()["disabled"] is False
    assert other.get("/api/v1/me", headers=crowd).status_code == 401  # old token stays dead
    fresh = world.login("dora")
    assert other.get("/api/v1/me", headers=fresh).status_code == 200


def test_a_new_password_refuses_old_tokens_and_the_old_password(world: World, other):
    admin = world.user("admin")
    expert = world.user("expert", "emil")
    r = world.client.patch("/api/v1/users/emil", json={"password": NEW_PASSWORD}, headers=admin)
    assert r.status_code == 200, r.text
    assert other.get("/api/v1/me", headers=expert).status_code == 401
    old = world.client.post("/api/v1/auth/token", data={"username": "emil", "password": PASSWORD})
    assert old.status_code == 401
    fresh = world.login("emil", NEW_PASSWORD)
    assert other.get("/api/v1/me", headers=fresh).json()["username"] == "emil"


@pytest.mark.parametrize(
    "body",
    [{}, {"disabled": "yes"}, {"disabled": 1}, {"password": "short"}, {"role": "admin"}],
    ids=["empty", "string", "number", "short-password", "unknown-field"],
)
def test_bad_account_changes_are_422_and_change_nothing(world: World, body):
    admin = world.user("admin")
    crowd = world.user("crowd", "fay")
    r = world.client.patch("/api/v1/users/fay", json=body, headers=admin)
    assert r.status_code == 422, r.text
    assert world.client.get("/api/v1/me", headers=crowd).status_code == 200


def test_account_changes_are_for_admins_and_known_names(world: World):
    admin = world.user("admin", "root1")
    crowd = world.user("crowd", "gus")
    r = world.client.patch("/api/v1/users/gus", json={"disabled": True}, headers=crowd)
    assert r.status_code == 403
    assert world.client.get("/api/v1/users", headers=crowd).status_code == 403
    assert (
        world.client.patch(
            "/api/v1/users/nobody", json={"disabled": True}, headers=admin
        ).status_code
        == 404
    )
    assert world.client.patch("/api/v1/users/gus", json={"disabled": True}).status_code == 401
    # The last enabled admin cannot be disabled (nobody could enable anyone again).
    last = world.client.patch("/api/v1/users/root1", json={"disabled": True}, headers=admin)
    assert last.status_code == 409, last.text
    assert world.client.get("/api/v1/me", headers=admin).status_code == 200


def test_usernames_are_unique_without_regard_to_case(world: World):
    admin = world.user("admin")
    world.user("crowd", "crowd1")
    r = world.client.post(
        "/api/v1/users",
        json={"username": "CROWD1", "password": PASSWORD, "role": "crowd"},
        headers=admin,
    )
    assert r.status_code == 409, r.text
    # Any case of the name signs in as the one account, and names it in PATCH.
    me = world.client.get("/api/v1/me", headers=world.login("Crowd1")).json()
    assert me["username"] == "crowd1"
    r = world.client.patch("/api/v1/users/CROWD1", json={"disabled": True}, headers=admin)
    assert r.status_code == 200 and r.json()["username"] == "crowd1"


def test_the_database_refuses_names_differing_only_in_case(world: World):
    with world.db.session() as session:
        create_person(session, "hal", PASSWORD, "crowd", world.settings)
    with pytest.raises(Exception, match="(?i)unique|duplicate"), world.db.session() as session:
        session.execute(
            text(
                "INSERT INTO people (username, role, password_hash, created_at, disabled,"
                " tokens_valid_after) VALUES ('HAL', 'crowd', 'x', CURRENT_TIMESTAMP,"
                " false, 0)"
            )
        )


def test_the_migration_renames_and_disables_names_that_collide_in_case(db_url):
    from alembic import command

    command.downgrade(alembic_config(db_url), "s001")
    db = Database(db_url)
    try:
        with db.engine.begin() as connection:
            for name in ("Ivy", "ivy", "IVY", "jo"):
                connection.execute(
                    text(
                        "INSERT INTO people (username, role, password_hash, created_at)"
                        " VALUES (:name, 'crowd', 'x', CURRENT_TIMESTAMP)"
                    ),
                    {"name": name},
                )
    finally:
        db.dispose()
    upgrade(db_url)
    db = Database(db_url)
    try:
        with db.engine.connect() as connection:
            rows = connection.execute(
                text("SELECT id, username, disabled FROM people ORDER BY id")
            ).fetchall()
    finally:
        db.dispose()
    (i1, n1, d1), (i2, n2, d2), (i3, n3, d3), (_, n4, d4) = rows
    assert (n1, bool(d1)) == ("Ivy", False)
    assert (n2, bool(d2)) == (f"ivy-{i2}", True)
    assert (n3, bool(d3)) == (f"IVY-{i3}", True)
    assert (n4, bool(d4)) == ("jo", False)


def _ladder(settings, *args: str, stdin: str | None = None) -> subprocess.CompletedProcess:
    env = dict(
        os.environ,
        LADDER_DATA_DIR=str(settings.data_dir),
        DATABASE_URL=settings.sqlalchemy_url,
        LADDER_SECRET_KEY=settings.secret,
        LADDER_ARGON2_MEMORY_KIB="8",
        LADDER_ARGON2_TIME_COST="1",
        LADDER_ARGON2_PARALLELISM="1",
    )
    return subprocess.run(
        [str(REPO / ".venv/bin/ladder"), *args],
        env=env,
        input=stdin,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_cli_disables_enables_sets_passwords_and_lists(world: World, settings):
    crowd = world.user("crowd", "kim")
    r = _ladder(settings, "users", "disable", "KIM")
    assert r.returncode == 0, r.stderr
    assert world.client.get("/api/v1/me", headers=crowd).status_code == 401
    listing = _ladder(settings, "users", "list")
    assert listing.returncode == 0, listing.stderr
    assert any(
        line.split("\t")[:3] == ["kim", "crowd", "disabled"] for line in listing.stdout.splitlines()
    ), listing.stdout
    assert _ladder(settings, "users", "enable", "kim").returncode == 0
    fresh = world.login("kim")
    r = _ladder(settings, "users", "passwd", "kim", stdin=NEW_PASSWORD + "\n")
    assert r.returncode == 0, r.stderr
    assert world.client.get("/api/v1/me", headers=fresh).status_code == 401
    world.login("kim", NEW_PASSWORD)
    unknown = _ladder(settings, "users", "disable", "nobody")
    assert unknown.returncode == 2 and len(unknown.stderr.strip().splitlines()) == 1
    short = _ladder(settings, "users", "passwd", "kim", "--password", "short")
    assert short.returncode == 2 and "password" in short.stderr
