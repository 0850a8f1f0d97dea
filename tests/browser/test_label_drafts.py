"""The labelling page's draft and reservation in Chromium: two tabs on one roll-out never write
over each other's labels, and a computer clock an hour fast neither expires a fresh reservation
nor deletes the draft (the server's clock decides)."""

from __future__ import annotations

import pytest
from browser_helpers import open_label_page, screenshot
from playwright.sync_api import expect
from test_label_page import dataset

pytestmark = pytest.mark.browser

STORED_DRAFT = (
    "JSON.parse(localStorage.getItem(Object.keys(localStorage)"
    ".find(k => k.includes('label-draft'))) || 'null')"
)

# This computer's clock an hour fast: Date (and Date.now) read an hour ahead; the page's
# monotonic clock (performance.now) and the server's are untouched.
FAST_CLOCK = """(() => {
  const shift = 3600 * 1000;
  const Real = Date;
  class Fast extends Real {
    constructor(...args) { if (args.length === 0) super(Real.now() + shift); else super(...args); }
    static now() { return Real.now() + shift; }
  }
  window.Date = Fast;
})();"""


def watched(page):
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    return errors


def test_a_stale_second_tab_never_writes_over_the_first_tabs_labels(context, server, data):
    crowd, admin = data.person("crowd"), data.person("admin")
    run_id = data.run()
    data.rollout(run_id, 10, "crowd", seed=41)
    tab1 = context.new_page()
    errors = watched(tab1)
    frames = open_label_page(tab1, server, crowd)
    tab2 = context.new_page()
    errors += watched(tab2)
    tab2.goto(server.url("/label"))
    tab2.wait_for_selector("#workspace:not([hidden])")
    assignment = "window.ladder.work.assignment.assignment_id"
    assert tab2.evaluate(assignment) == tab1.evaluate(assignment)

    # Tab 1 labels four frames, each with its own correction.
    tab1.bring_to_front()
    tab1.locator("#overlay").focus()
    for _ in range(4):
        for key in ["d", "d", "w"]:
            tab1.keyboard.press(key)
        tab1.keyboard.press("Enter")
    given = tab1.evaluate("window.ladder.work.labels.slice(0, 4)")

    # Tab 2, opened before those labels, says they were given elsewhere and shows them; one
    # Enter there leaves them as tab 1 gave them, in the draft and on tab 2's screen.
    tab2.bring_to_front()
    expect(tab2.locator("#status")).to_contain_text("another tab")
    screenshot(tab2, "label-other-tab")
    tab2.locator("#overlay").focus()
    tab2.keyboard.press("Enter")
    stored = tab2.evaluate(STORED_DRAFT)
    assert stored["labels"][:4] == given
    assert tab2.evaluate("window.ladder.work.labels.slice(0, 4)") == given

    # Tab 2 finishes and submits: the first four frames are stored with tab 1's labels, and
    # tab 1 says the roll-out was submitted elsewhere.
    submit = tab2.get_by_role("button", name="Submit all labels")
    while submit.is_disabled():
        tab2.keyboard.press("Enter")
    submit.click()
    tab2.wait_for_selector("#done:not([hidden])")
    tab1.wait_for_selector("#done:not([hidden])")
    assert "In another tab" in tab1.inner_text("#done-text")
    rows = dataset(server, run_id, "crowd", admin)
    checked = 0
    for label, frame in zip(given, frames[:4], strict=True):
        if frame["frame_id"] in rows:
            r, e, _, t = rows[frame["frame_id"]]["control"]
            assert [r, e, t] == pytest.approx(label, abs=1e-12)
            checked += 1
    assert checked >= 2  # frame 1 is never a mixed-in known answer
    assert errors == []


def test_a_clock_an_hour_fast_keeps_the_reservation_and_the_draft(browser, server, data):
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    ctx.set_default_timeout(30_000)
    ctx.add_init_script(FAST_CLOCK)
    try:
        page = ctx.new_page()
        errors = watched(page)
        crowd = data.person("crowd")
        run_id = data.run()
        data.rollout(run_id, 5, "crowd", seed=42)
        open_label_page(page, server, crowd)
        assert page.evaluate("Date.now() - (performance.timeOrigin + performance.now())") > 3.5e6
        page.locator("#overlay").focus()
        page.keyboard.press("d")
        page.keyboard.press("Enter")
        # Several expiry checks (every second) and renewals (every 1.5 s here) later, the
        # reservation stands and its time left is the server's: about 30 minutes.
        page.wait_for_timeout(4000)
        assert page.locator("#workspace").is_visible() and not page.locator("#expired").is_visible()
        lease = page.inner_text("#lease")
        assert "Reserved for you for another" in lease and " min" in lease, lease
        minutes = int(lease.split("another ")[1].split(" min")[0])
        assert 25 <= minutes <= 30
        draft = page.evaluate(STORED_DRAFT)
        assert draft is not None and draft["done"][0] is True
        page.reload()
        page.wait_for_selector("#workspace:not([hidden])")
        assert "Resumed your draft" in page.inner_text("#status")
        page.wait_for_timeout(2500)
        assert page.locator("#workspace").is_visible()

        # Renewals that cannot reach the server: said, and the draft stays.
        page.route("**/renew", lambda route: route.abort())
        expect(page.locator("#lease")).to_contain_text("Could not reach the server")
        page.wait_for_timeout(2000)
        assert page.locator("#workspace").is_visible() and page.evaluate(STORED_DRAFT)
        page.unroute("**/renew")
        expect(page.locator("#lease")).to_contain_text("Reserved for you for another")

        # Only the server ends it: once its own clock passes the end, the page says so.
        from sqlalchemy import update

        from backend.db.base import utcnow
        from backend.db.models import Assignment

        assignment = page.evaluate("window.ladder.work.assignment.assignment_id")
        with server.db.session() as s:
            s.execute(
                update(Assignment).where(Assignment.id == assignment).values(expires_at=utcnow())
            )
        page.wait_for_selector("#expired:not([hidden])", timeout=10_000)
        assert page.evaluate(STORED_DRAFT) is None
        assert errors == []
    finally:
        ctx.close()
