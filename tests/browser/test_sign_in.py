"""Sign-in, sign-out, navigation by role, CSRF and escaping, in Chromium."""

from __future__ import annotations

import re

import pytest
from browser_helpers import PASSWORD, screenshot, sign_in

pytestmark = pytest.mark.browser


def nav_titles(page) -> list[str]:
    return page.locator("header nav a").all_inner_texts()


def test_sign_in_shows_the_pages_of_each_role_and_sign_out_ends_the_session(page, server, data):
    crowd = data.person("crowd")
    page.goto(server.url("/label"))
    # Not signed in: sent to the sign-in page, and back to /label afterwards.
    assert "/login?next=/label" in page.url
    screenshot(page, "login")
    page.get_by_label("Username").fill(crowd)
    page.get_by_label("Password").fill(PASSWORD)
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_url(re.compile(r"/label$"))
    assert nav_titles(page) == ["Label", "My work", "Tutorial"]
    assert page.locator("#whoami").inner_text() == crowd

    session = next(c for c in page.context.cookies() if c["name"] == "ladder_session")
    page.get_by_role("button", name="Sign out").click()
    page.wait_for_url(re.compile(r"/login\?notice=signed-out"))
    assert "You are signed out." in page.inner_text("main")
    page.goto(server.url("/label"))
    assert "/login" in page.url
    # The API no longer accepts the browser either.
    assert page.request.get(server.url("/api/v1/me")).status == 401
    # Not just forgotten by this browser: the session itself is over, so a copy of the old
    # cookie (kept by another tab, or stolen) signs nobody in.
    page.context.add_cookies([session])
    me = page.request.get(server.url("/api/v1/me"))
    assert me.status == 401 and "signed out" in me.json()["detail"]
    page.goto(server.url("/label"))
    assert "/login" in page.url


def test_admins_see_the_dashboard_and_crowd_workers_may_not(page, server, data):
    admin = data.person("admin")
    sign_in(page, server, admin)
    assert page.url.endswith("/admin")
    assert nav_titles(page) == ["Tutorial", "Dashboard", "People", "Review", "API docs"]
    page.goto(server.url("/"))
    screenshot(page, "home-admin")

    page.get_by_role("button", name="Sign out").click()
    crowd = data.person("crowd")
    sign_in(page, server, crowd)
    response = page.goto(server.url("/admin"))
    assert response.status == 403
    assert "The dashboard is for admins." in page.inner_text("main")
    screenshot(page, "forbidden")
    page.goto(server.url("/logout"))  # typed in: asks, does not sign out on a GET
    screenshot(page, "logout")
    assert page.request.get(server.url("/api/v1/me")).status == 200
    assert page.request.get(server.url("/api/v1/admin/overview")).status == 403
    page.get_by_role("main").get_by_role("button", name="Sign out").click()
    page.wait_for_url(re.compile(r"/login\?notice=signed-out"))


def test_a_wrong_password_is_refused_plainly(page, server, data):
    crowd = data.person("crowd")
    page.goto(server.url("/login"))
    page.get_by_label("Username").fill(crowd)
    page.get_by_label("Password").fill("not-the-password")
    page.get_by_role("button", name="Sign in").click()
    assert (
        page.locator("#login-error").inner_text()
        == "That username and password do not match an account."
    )
    assert page.get_by_label("Username").input_value() == crowd
    assert page.get_by_label("Password").input_value() == ""


def test_form_posts_and_api_calls_without_their_csrf_token_are_refused(page, server, data):
    crowd = data.person("crowd")
    # Sign-in form without its token (a cross-site form would have none): refused, not signed in.
    page.goto(server.url("/login"))
    r = page.request.post(
        server.url("/login"), form={"username": crowd, "password": PASSWORD}, max_redirects=0
    )
    assert r.status == 403
    assert "refused" in r.text()
    assert page.context.cookies() == [
        c for c in page.context.cookies() if c["name"] != "ladder_session"
    ]
    # A token from another form (the nonce cookie does not match) is refused too.
    r = page.request.post(
        server.url("/login"),
        form={"username": crowd, "password": PASSWORD, "csrf_token": "0" * 64},
        max_redirects=0,
    )
    assert r.status == 403

    sign_in(page, server, crowd)
    token = page.locator('meta[name="csrf-token"]').get_attribute("content")
    assert re.fullmatch(r"[0-9a-f]{64}", token)
    # Cookie-authenticated state changes need the token: sign-out form, and the JSON API.
    assert page.request.post(server.url("/logout"), form={}, max_redirects=0).status == 403
    assert page.request.post(server.url("/api/v1/assignments")).status == 403
    assert page.request.post(server.url("/api/v1/tutorial/sim/reset"), data={}).status == 403
    ok = page.request.post(
        server.url("/api/v1/tutorial/sim/reset"), data={}, headers={"X-CSRF-Token": token}
    )
    assert ok.status == 200
    # Still signed in after the refused sign-out.
    assert page.request.get(server.url("/api/v1/me")).json()["username"] == crowd


def test_a_username_containing_markup_is_refused_and_echoed_only_as_text(page, server, data):
    # Such names can no longer be created (USERNAME_PATTERN) and do not sign in; a row left from
    # before the rule is refused like any wrong sign-in, and the name typed is echoed back into
    # the form as text, never as markup.
    name = data.person_named('<script>alert("x")</script><b>bold</b>', "crowd")
    page.goto(server.url("/login"))
    page.get_by_label("Username").fill(name)
    page.get_by_label("Password").fill(PASSWORD)
    page.get_by_role("button", name="Sign in").click()
    assert (
        page.locator("#login-error").inner_text()
        == "That username and password do not match an account."
    )
    assert "/login" in page.url
    assert page.get_by_label("Username").input_value() == name
    assert page.locator("main b, form b").count() == 0  # no element was made from the name
    screenshot(page, "escaped-username")
    # The page fixture fails the test if any dialog opened or script error happened.
