"""Small things a person meets on the pages, in Chromium: the JSON-lines download is a named
.jsonl file, an ended session is said on the sign-in page, the time axis reads as clock times
early in a run, the plots' legends cover no point, and the cost units are explained."""

from __future__ import annotations

import re

import pytest
from browser_helpers import sign_in
from test_admin_page import analytical_labels, evaluate

pytestmark = pytest.mark.browser

# In a matplotlib SVG: does the legend overlap the plotting area, and how many of the plot's
# points and lines does it cover?
LEGEND_OVERLAPS = """(() => {
  const box = (el) => el.getBoundingClientRect();
  const hit = (a, b) =>
    a.left < b.right && b.left < a.right && a.top < b.bottom && b.top < a.bottom;
  const legend = box(document.getElementById('legend_1'));
  const marks = [...document.querySelectorAll('[id^=PathCollection_] use, [id^=line2d_] path')]
    .filter((el) => !el.closest('#legend_1, [id^=xtick_], [id^=ytick_]'));
  return {
    axes: hit(legend, box(document.getElementById('patch_2'))),
    marks: marks.filter((m) => hit(legend, box(m))).length,
  };
})()"""


def test_the_json_lines_download_is_a_named_jsonl_file(page, server, data):
    admin = data.person("admin")
    run_id = data.run()
    analytical_labels(server, run_id, seed=51)
    sign_in(page, server, admin)
    row = page.locator(f'#runs-body tr[data-run-id="{run_id}"]')
    with page.expect_download() as download:
        row.get_by_role("link", name="JSON lines").click()
    assert download.value.suggested_filename == f"run{run_id}-all.jsonl"
    with page.expect_download() as download:
        row.get_by_role("link", name="NPZ").click()
    assert download.value.suggested_filename == f"run{run_id}-all.npz"


def test_the_sign_in_page_says_when_a_session_ended(page, server, data):
    crowd = data.person("crowd")
    data.run()  # no work: the page asks for some every 0.7 s here
    sign_in(page, server, crowd, next_path="/label")
    page.wait_for_selector("#no-work:not([hidden])")
    # The session stops working (expired, or ended elsewhere): the page's next request is refused.
    cookie = next(c for c in page.context.cookies() if c["name"] == "ladder_session")
    page.context.add_cookies([{**cookie, "value": "ended"}])
    page.wait_for_url(re.compile(r"/login\?"), timeout=10_000)
    notice = page.get_by_role("status").filter(has_text="session ended")
    assert notice.is_visible(), page.inner_text("main")
    # Signing in again goes back to where the person was.
    page.get_by_label("Username").fill(crowd)
    page.get_by_label("Password").fill("correct-horse-battery")
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_url(re.compile(r"/label$"))
    # A page asked for with an ended session says so too.
    cookie = next(c for c in page.context.cookies() if c["name"] == "ladder_session")
    page.context.add_cookies([{**cookie, "value": "ended"}])
    page.goto(server.url("/tutorial"))
    assert "/login" in page.url and "session ended" in page.inner_text("main")


def test_plots_read_clock_times_early_on_and_their_legends_cover_no_point(page, server, data):
    admin = data.person("admin")
    run_id = data.run()
    # Seconds into a run: two charges and two evaluations.
    analytical_labels(server, run_id, seed=52)
    analytical_labels(server, run_id, seed=53)
    evaluate(server, run_id, "analytical", [0, 1, 2, 2])
    evaluate(server, run_id, "analytical", [2, 2, 2, 2])
    sign_in(page, server, admin)
    assert "paper's units" in page.inner_text("#cost-units")
    assert re.search(r"0\.01 .*0\.1 .*1\.0", page.inner_text("#cost-units"))
    figure = page.locator(f'#run-plots figure[data-run-id="{run_id}"]')
    figure.wait_for()
    score_url = figure.locator("img").first.get_attribute("src")
    overview = server.api("GET", "/admin/overview", admin).json()
    run = next(r for r in overview["runs"] if r["id"] == run_id)

    page.goto(server.url(run["cost_plot_url"]))
    ticks = page.evaluate(
        "[...document.querySelectorAll('[id^=xtick_] text')].map(t => t.textContent)"
    )
    assert ticks and all(re.fullmatch(r"\d\d:\d\d", t) for t in ticks), ticks

    for url in (score_url, run["cost_plot_url"]):
        page.goto(server.url(url))
        overlaps = page.evaluate(LEGEND_OVERLAPS)
        assert overlaps == {"axes": False, "marks": 0}, (url, overlaps)
