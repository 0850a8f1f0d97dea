"""For the person labelling, in Chromium: the instructions panel, the reservation's countdown,
"I can't tell" on a frame (sent, stored as such, not paid), the person's own history and
earnings, and the tutorial before real work when the server requires it; each at 375 px and
from the keyboard."""

from __future__ import annotations

import json
import re

import pytest
from browser_helpers import open_label_page, screenshot, sign_in

from backend.health import free_port, server_env, start_server

pytestmark = pytest.mark.browser


def test_the_instructions_open_from_the_keyboard_with_their_pictures(page, server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 3, "crowd", seed=61)
    page.set_viewport_size({"width": 375, "height": 800})
    open_label_page(page, server, crowd)
    details = page.locator("#instructions")
    assert details.get_attribute("open") is None  # closed: the frame stays in view
    page.locator("#instructions summary").focus()
    page.keyboard.press("Enter")
    assert details.get_attribute("open") is not None
    text = page.inner_text("#instructions")
    for words in ["The goal", "gripper", "A good correction", "I can't tell"]:
        assert words in text, words
    images = page.locator("#instructions img")
    assert images.count() == 3
    for i in range(3):
        img = images.nth(i)
        img.scroll_into_view_if_needed()
        assert page.evaluate("el => el.complete && el.naturalWidth === 500", img.element_handle())
        assert img.get_attribute("alt")
        box = img.bounding_box()
        assert box["x"] >= 0 and box["x"] + box["width"] <= 375
    assert page.evaluate("document.documentElement.scrollWidth") <= 375
    screenshot(page, "label-instructions-phone", full_page=True)


def test_the_countdown_shows_the_reservation_by_the_servers_clock(page, server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 3, "crowd", seed=62)
    # The page renews the lease as it opens and then every 1.5 s here, and each answer restarts
    # the countdown: let the first renewal through, read after its answer, and fail the later
    # ones (the page keeps counting down by the last answer, as when the server is unreachable).
    renewed: list[bool] = []

    def first_renewal_only(route) -> None:
        if renewed:
            route.abort()
        else:
            renewed.append(True)
            route.continue_()

    page.route("**/renew", first_renewal_only)
    with page.expect_response(lambda r: r.url.endswith("/renew")):
        open_label_page(page, server, crowd)
    countdown = page.locator("#countdown")
    for _ in range(100):
        if countdown.inner_text():
            break
        page.wait_for_timeout(100)
    minutes, seconds = map(int, re.fullmatch(r"(\d+):(\d\d)", countdown.inner_text()).groups())
    left = 60 * minutes + seconds
    assert 1700 <= left <= 1805  # a fresh 30-minute reservation (the Date header's whole seconds)
    assert countdown.get_attribute("role") == "timer"
    page.wait_for_timeout(2200)
    m2, s2 = map(int, countdown.inner_text().split(":"))
    assert 60 * m2 + s2 < left


def test_i_cant_tell_is_sent_stored_as_such_and_not_paid(page, server, data):
    crowd, admin = data.person("crowd"), data.person("admin")
    run_id = data.run()
    rollout_id = data.rollout(run_id, 5, "crowd", seed=63)
    frames = open_label_page(page, server, crowd)
    page.locator("#overlay").focus()
    page.keyboard.press(".")
    page.keyboard.press("x")
    assert page.locator("#unsure").get_attribute("aria-pressed") == "true"
    assert "I can't tell" in page.inner_text("#status")
    page.keyboard.press("x")  # X again takes it back
    assert page.locator("#unsure").get_attribute("aria-pressed") == "false"
    page.keyboard.press("x")
    # "." stepped past the first frame: one Enter fewer reaches the last, then Submit has the
    # focus. (One Enter more would press "Next roll-out" once the labels are in, and hide them.)
    for _ in frames[1:]:
        page.keyboard.press("Enter")
    assert page.evaluate("document.activeElement.id") == "submit", page.inner_text("#status")
    page.keyboard.press("Enter")
    page.wait_for_selector("#done:not([hidden])")
    assert "1 marked “I can't tell”, not paid" in page.inner_text("#done-text")

    r = server.api("GET", f"/runs/{run_id}/dataset?tier=crowd&format=jsonl", admin)
    stored = {
        row["frame_id"] for row in map(json.loads, r.text.splitlines())
        if row["rollout_id"] == rollout_id
    }  # fmt: skip
    assert stored == {f["frame_id"] for f in frames} - {frames[1]["frame_id"]}
    me = server.api("GET", "/me/submissions", crowd).json()
    assert me["unsure"] == 1 and me["submissions"][0]["labels"] == 4


def test_my_work_lists_my_rollouts_and_earnings_at_375_px(page, server, data):
    crowd = data.person("crowd")
    run_id = data.run(name="history run")
    data.rollout(run_id, 4, "crowd", seed=64)
    page.set_viewport_size({"width": 375, "height": 800})
    frames = open_label_page(page, server, crowd)
    page.locator("#overlay").focus()
    for _ in frames:
        page.keyboard.press("Enter")
    page.keyboard.press("Enter")
    page.wait_for_selector("#done:not([hidden])")
    # From the keyboard: the "My work" link in the header.
    page.get_by_role("link", name="My work").focus()
    page.keyboard.press("Enter")
    page.wait_for_url("**/history")
    page.wait_for_selector("#history-body td.num")
    assert page.inner_text("#rollouts") == "1"
    assert page.inner_text("#labels") == "4"
    me = server.api("GET", "/me/submissions", crowd).json()
    assert page.inner_text("#earned") == f"{me['earned']:.3f}"
    row = page.inner_text("#history-body tr")
    assert "history run" in row
    assert page.evaluate("document.documentElement.scrollWidth") <= 375
    screenshot(page, "history-phone", full_page=True)
    page.set_viewport_size({"width": 1280, "height": 800})
    screenshot(page, "history")


@pytest.fixture
def tutorial_server(server):
    """A second server process on the same data, with LADDER_REQUIRE_TUTORIAL=1."""
    port = free_port()
    proc = start_server(server_env(server.settings, LADDER_REQUIRE_TUTORIAL="1"), port)
    try:
        yield type(server)(f"http://127.0.0.1:{port}", server.settings, server.db, server.store)
    finally:
        proc.terminate()
        proc.wait(10)


def test_with_the_tutorial_required_work_comes_after_it(page, tutorial_server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 3, "crowd", seed=65)
    page.set_viewport_size({"width": 375, "height": 800})
    sign_in(page, tutorial_server, crowd, next_path="/label")
    panel = page.locator("#tutorial-first")
    assert panel.is_visible()
    assert "0 of" in panel.inner_text()
    assert page.locator("#workspace").count() == 0
    assert page.evaluate("document.documentElement.scrollWidth") <= 375
    screenshot(page, "label-tutorial-first")
    # The tutorial's practice frames answered (as its page does), the work is there.
    for item in tutorial_server.api("GET", "/tutorial/practice", crowd).json()["items"]:
        r = tutorial_server.api(
            "POST", f"/tutorial/practice/{item['id']}/answer", crowd, json={"control": [0] * 4}
        )
        assert r.status_code == 200, r.text
    page.get_by_role("link", name="Label", exact=True).focus()
    page.keyboard.press("Enter")
    page.wait_for_selector("#workspace:not([hidden])")
