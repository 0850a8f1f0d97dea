"""Every page at 375 px wide and with the keyboard alone (issue 13, build 5), in Chromium.

For each page: nothing wider than a 375 px phone (no sideways scrolling of the page; wide tables
scroll inside their own box), Tab visits the page's controls in their order, each one on screen
and with a visible focus ring, and the page's main action is done with Tab and Enter only (no
click, no focus() from the test).
"""

from __future__ import annotations

import uuid

import pytest
from browser_helpers import PASSWORD, PHONE, no_sideways_scroll, screenshot, sign_in

from backend.db.models import Label

pytestmark = pytest.mark.browser

# How many Tab stops are walked and checked one by one (the rest of a long list is the same
# markup repeated).
CHECKED_STOPS = 40

FOCUSABLE = """() => [...document.querySelectorAll(
      'a[href], button, input, select, textarea, summary, [tabindex]')]
    .filter(e => e.tabIndex >= 0 && !e.disabled && e.type !== 'hidden'
                 && e.checkVisibility({visibilityProperty: true}))"""


def focused(page) -> dict:
    """What has the keyboard focus: its description, where it is, whether its ring shows, and
    whether it is the next stop after the last one (no control skipped; the page may re-render
    meanwhile, so this is judged by document order, not by a list taken earlier)."""
    return page.evaluate(
        "() => { const stops = ("
        + FOCUSABLE
        + """)();
            const e = document.activeElement;
            const prev = window.__lastStop;
            const after = (a, b) =>
                !!(a.compareDocumentPosition(b) & Node.DOCUMENT_POSITION_FOLLOWING);
            const known = prev && prev.isConnected;
            const skipped = known
                ? stops.filter(s => s !== e && after(prev, s) && after(s, e)).length : 0;
            window.__lastStop = e;
            const r = e.getBoundingClientRect();
            const s = getComputedStyle(e);
            const text = (e.innerText || e.value || e.getAttribute('aria-label') || '').trim();
            return {
                what: e.tagName + '#' + e.id + ' ' + text.slice(0, 40),
                listed: stops.includes(e),
                onwards: !known || after(prev, e),
                skipped: skipped,
                left: r.left, right: r.right, top: r.top, bottom: r.bottom,
                width: r.width, height: r.height,
                ring: (s.outlineStyle !== 'none' && parseFloat(s.outlineWidth) > 0)
                      || s.boxShadow !== 'none',
                body: e === document.body,
                scroller: e.scrollWidth > e.clientWidth || e.scrollHeight > e.clientHeight,
            };
        }"""
    )


def from_the_top(page) -> None:
    """Put the keyboard's starting point before the page's first control (as a fresh load
    without autofocus does): the next Tab goes to the first control."""
    page.evaluate(
        """() => {
            const start = document.createElement('span');
            start.tabIndex = -1;
            document.body.prepend(start);
            start.focus();
            window.__lastStop = start;
            window.scrollTo(0, 0);
        }"""
    )


def walk_the_tab_order(page) -> None:
    """Tab from the top: the stops are the page's controls in their order, none skipped (and the
    boxes that scroll a wide table, which Chromium lets the keyboard scroll), each on screen
    (the page scrolls to it, and it fits the phone's width) and drawn with a focus ring."""
    total = len(page.evaluate(f"({FOCUSABLE})().map(e => e.tagName)"))
    assert total > 0
    wanted = min(total, CHECKED_STOPS)
    from_the_top(page)
    visited = 0
    for _ in range(2 * wanted):
        page.keyboard.press("Tab")
        f = focused(page)
        assert not f["body"], f"Tab left the page after {visited} of {total} controls"
        assert f["listed"] or f["scroller"], f"Tab stopped on {f['what']}, not a control"
        assert f["onwards"] and f["skipped"] == 0, f"Tab went back or skipped a control: {f}"
        assert f["ring"], f"no visible focus on {f['what']}"
        assert f["left"] >= -0.5 and f["right"] <= PHONE["width"] + 0.5, f
        assert f["bottom"] > 0 and f["top"] < PHONE["height"], f"{f['what']} is off screen"
        assert f["width"] >= 8 and f["height"] >= 8, f"{f['what']} is too small to see: {f}"
        visited += f["listed"]
        if visited >= wanted:
            return
    raise AssertionError(f"{visited} of {wanted} controls reached with {2 * wanted} Tabs")


def tab_to(page, matches: str, most: int = 300) -> None:
    """Press Tab until the focused element matches `matches` (a JS expression over `e`)."""
    for _ in range(most):
        page.keyboard.press("Tab")
        if page.evaluate(f"(e => {matches})(document.activeElement)"):
            return
    raise AssertionError(f"Tab never reached an element where {matches}")


def named(text: str) -> str:
    """JS: the focused element's text (what a screen reader names it) is `text`."""
    return f"(e.innerText || e.value || '').trim().replace(/\\s+/g, ' ') === {text!r}"


def label_field(label_text: str) -> str:
    """JS: the focused element is the field labelled `label_text`."""
    return f"e.labels && [...e.labels].some(l => l.innerText.trim() === {label_text!r})"


def labelled_run(server, data) -> tuple[int, str]:
    """A run with one roll-out labelled by a crowd worker through the API; (run id, worker)."""
    crowd = data.person("crowd")
    run_id = data.run(name="phone run")
    data.rollout(run_id, 4, "crowd", seed=41)
    a = server.api("POST", "/assignments", crowd).json()
    labels = [{"frame_id": f["frame_id"], "control": [0.05, 0.004, 0.0, 0.0]} for f in a["frames"]]
    r = server.api(
        "POST", f"/assignments/{a['assignment_id']}/labels", crowd, json={"labels": labels}
    )
    assert r.status_code == 201, r.text
    return run_id, crowd


def open_on_a_phone(page, server, who: str, path: str, shot: str | None = None) -> None:
    """Sign in, open `path` at 375 px, check its width and its Tab order (and screenshot it)."""
    sign_in(page, server, who)
    page.set_viewport_size(PHONE)
    page.goto(server.url(path))
    page.wait_for_load_state("networkidle")
    no_sideways_scroll(page)
    if shot:
        screenshot(page, shot, full_page=True)
    walk_the_tab_order(page)
    from_the_top(page)


# --- the admin console ----------------------------------------------------------------------


def test_the_dashboard_at_375_px_opens_a_run_with_tab_and_enter(page, server, data):
    admin = data.person("admin")
    run_id, _ = labelled_run(server, data)
    open_on_a_phone(page, server, admin, "/admin", "admin-phone")
    tab_to(page, f"e.getAttribute('href') === '/admin/runs/{run_id}'")
    page.keyboard.press("Enter")
    page.wait_for_url(f"**/admin/runs/{run_id}")


def test_the_dashboards_refresh_keeps_the_keyboards_place(page, server, data):
    # The runs table is rebuilt every few seconds: the focused link must stay focused.
    admin = data.person("admin")
    run_id, _ = labelled_run(server, data)
    sign_in(page, server, admin)
    page.goto(server.url("/admin"))
    page.wait_for_load_state("networkidle")
    href = f"/admin/runs/{run_id}"
    tab_to(page, f"e.getAttribute('href') === '{href}'")
    page.evaluate("window.ladder.refresh()")
    after = page.evaluate(
        "() => ({href: document.activeElement.getAttribute('href'), "
        "fresh: document.activeElement.isConnected})"
    )
    assert after == {"href": href, "fresh": True}, after
    page.keyboard.press("Enter")
    page.wait_for_url(f"**{href}")


def test_the_new_run_form_at_375_px_creates_a_run_with_tab_and_enter(page, server, data):
    admin = data.person("admin")
    open_on_a_phone(page, server, admin, "/admin/runs/new", "console-run-form-phone")
    tab_to(page, label_field("name"))
    page.keyboard.type("made on a phone")
    tab_to(page, label_field("analytical demonstrations"))
    page.keyboard.type("2")
    tab_to(page, named("Create the run"))
    page.keyboard.press("Enter")
    page.wait_for_url("**/admin/runs/*?done=created")
    no_sideways_scroll(page)
    made = server.api("GET", "/runs", admin).json()[-1]
    assert made["name"] == "made on a phone"


def test_a_runs_page_at_375_px_is_paused_and_resumed_with_tab_and_enter(page, server, data):
    admin = data.person("admin")
    run_id, _ = labelled_run(server, data)
    open_on_a_phone(page, server, admin, f"/admin/runs/{run_id}")
    tab_to(page, named("Pause"))
    page.keyboard.press("Enter")
    page.wait_for_url("**done=paused")
    assert server.api("GET", f"/runs/{run_id}", admin).json()["status"] == "paused"
    no_sideways_scroll(page)
    tab_to(page, named("Resume"))
    page.keyboard.press("Enter")
    page.wait_for_url("**done=resumed")


def test_the_people_page_at_375_px_adds_a_person_with_tab_and_enter(page, server, data):
    admin = data.person("admin")
    open_on_a_phone(page, server, admin, "/admin/people")
    name = f"phone{uuid.uuid4().hex[:6]}"
    tab_to(page, label_field("Username"))
    page.keyboard.type(name)
    page.keyboard.press("Tab")
    page.keyboard.type(PASSWORD)
    tab_to(page, named("Add"))
    page.keyboard.press("Enter")
    page.wait_for_url("**done=created**")
    no_sideways_scroll(page)
    assert name in {u["username"] for u in server.api("GET", "/users", admin).json()}


def test_the_review_page_at_375_px_rejects_a_label_with_tab_and_enter(page, server, data):
    admin = data.person("admin")
    run_id, _ = labelled_run(server, data)
    with server.db.session(write=False) as s:
        newest = max(i for (i,) in s.query(Label.id).filter(Label.run_id == run_id))
    open_on_a_phone(page, server, admin, f"/admin/review?run={run_id}")
    tab_to(page, named(f"Reject label {newest}"))
    page.keyboard.press("Enter")
    page.wait_for_url("**done=reviewed**")
    no_sideways_scroll(page)
    exported = server.api("GET", f"/runs/{run_id}/dataset?format=jsonl", admin).text
    assert f'"label_id": {newest},' not in exported and len(exported.splitlines()) == 3


def test_the_known_answers_page_at_375_px_downloads_the_earnings_with_tab_and_enter(
    page, server, data
):
    admin = data.person("admin")
    data.known_answers()
    open_on_a_phone(page, server, admin, "/admin/known-answers", "console-known-answers-phone")
    tab_to(page, named("Earnings (CSV)"))
    with page.expect_download() as info:
        page.keyboard.press("Enter")
    assert info.value.suggested_filename == "earnings.csv"
    tab_to(page, named("People"))
    page.keyboard.press("Enter")
    page.wait_for_url("**/admin/people")


# --- the people's pages ---------------------------------------------------------------------


def test_the_sign_in_page_at_375_px_signs_in_with_tab_and_enter(page, server, data):
    crowd = data.person("crowd")
    page.set_viewport_size(PHONE)
    page.goto(server.url("/login"))
    no_sideways_scroll(page)
    screenshot(page, "login-phone")
    walk_the_tab_order(page)
    from_the_top(page)
    tab_to(page, label_field("Username"))
    page.keyboard.type(crowd)
    tab_to(page, label_field("Password"))
    page.keyboard.type(PASSWORD)
    page.keyboard.press("Enter")
    page.wait_for_url(lambda url: "/login" not in url)


def test_my_work_at_375_px_is_reached_from_the_labelling_page_with_tab_and_enter(
    page, server, data
):
    _, crowd = labelled_run(server, data)
    data.rollout(data.run(name="phone work"), 4, "crowd", seed=42)
    open_on_a_phone(page, server, crowd, "/label")
    page.wait_for_selector("#workspace:not([hidden])")
    tab_to(page, named("My work"))
    page.keyboard.press("Enter")
    page.wait_for_url("**/history")
    page.wait_for_load_state("networkidle")
    no_sideways_scroll(page)
    walk_the_tab_order(page)


def test_the_tutorial_at_375_px_moves_the_robot_with_tab_and_enter(page, server, data):
    crowd = data.person("crowd")
    open_on_a_phone(page, server, crowd, "/tutorial", "tutorial-phone")
    page.wait_for_function("() => document.getElementById('sim-counter').innerText.includes('of')")
    tab_to(page, named("Move the robot"))
    page.keyboard.press("Enter")
    page.wait_for_function(
        "() => document.getElementById('sim-counter').innerText.startsWith('Step 1')"
    )
    no_sideways_scroll(page)
