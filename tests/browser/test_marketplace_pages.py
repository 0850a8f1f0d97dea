"""Crowd marketplaces in Chromium (issue 14, build 2): the round trip of an MTurk HIT against a
local stand-in of MTurk (its HIT page framing the labelling page as MTurk's ExternalQuestion
does, and its /mturk/externalSubmit endpoint receiving the posted form), MTurk's preview, a
forged link refused inside the frame, and Prolific's completion redirect.

The server here is its own (the stand-in's origin allowed by LADDER_MTURK_SUBMIT_ORIGINS); the
runs and roll-outs are made through the service layer, as in the other pages' tests. Screenshots:
marketplace-mturk-*.png (docs/pages.md).
"""

from __future__ import annotations

import html
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlencode, urlsplit

import pytest
from browser_helpers import Data, Server, running_server, screenshot

pytestmark = pytest.mark.browser

WORKER = "A3STANDINWORKER1"
HIT = "3HITSTANDIN0000000000000000001"
PID, STUDY = "6a1b2c3d4e5f60718293a4b5", "6a1b2c3d4e5f60718293a4b6"
FRAMES = 6


class StandIn:
    """A local stand-in of MTurk: /hit frames the ExternalQuestion's page with MTurk's
    parameters; /mturk/externalSubmit records what the frame posts and says it got it."""

    def __init__(self) -> None:
        self.received: list[dict[str, str]] = []
        self.page_url = ""  # the ExternalQuestion's URL, set by the test
        stand_in = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # quiet
                pass

            def _send(self, body: str, status: int = 200) -> None:
                data = body.encode()
                self.send_response(status)
                self.send_header("Content-Type", "text/html; charset=utf-8")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def do_GET(self) -> None:
                parts = urlsplit(self.path)
                if parts.path != "/hit":
                    self._send("not here", 404)
                    return
                query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
                query.setdefault("turkSubmitTo", stand_in.origin)
                src = f"{stand_in.page_url}&{urlencode(query)}"
                preview = query.get("assignmentId") == "ASSIGNMENT_ID_NOT_AVAILABLE"
                self._send(
                    "<!doctype html><html><head><title>Stand-in of MTurk</title>"
                    "<style>body{margin:0;font:14px sans-serif;background:#f3f3f3}"
                    "header{background:#232f3e;color:#fff;padding:8px 16px}"
                    "iframe{border:0;width:100%;background:#fff}</style></head><body>"
                    "<header><strong>Stand-in of Amazon Mechanical Turk</strong> · HIT "
                    f"{html.escape(query.get('hitId', ''))} · "
                    + ("preview: accept the HIT to work on it" if preview else "accepted")
                    + f"</header><iframe src='{html.escape(src)}' height='900'></iframe>"
                    "</body></html>"
                )

            def do_POST(self) -> None:
                if urlsplit(self.path).path != "/mturk/externalSubmit":
                    self._send("not here", 404)
                    return
                length = int(self.headers.get("Content-Length", "0"))
                form = {k: v[-1] for k, v in parse_qs(self.rfile.read(length).decode()).items()}
                stand_in.received.append(form)
                rows = "".join(
                    f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>"
                    for k, v in form.items()
                )
                self._send(
                    "<!doctype html><html><head><title>Results submitted</title></head>"
                    "<body style='font:14px sans-serif;padding:16px'>"
                    "<h1 id='submitted'>HIT submitted to the stand-in of MTurk</h1>"
                    f"<table>{rows}</table></body></html>"
                )

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.origin = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(scope="module")
def stand_in() -> Iterator[StandIn]:
    s = StandIn()
    yield s
    s.close()


@pytest.fixture(scope="module")
def market_server(tmp_path_factory, stand_in) -> Iterator[Server]:
    """A server of its own whose settings allow the stand-in as turkSubmitTo."""
    with running_server(
        tmp_path_factory.mktemp("ladder-market"),
        "marketplace-browser-tests-secret-key-long-enough",
        timeout=180,  # a busy machine
        LADDER_MTURK_SUBMIT_ORIGINS=stand_in.origin,
    ) as server:
        yield server


def waiting_rollout(server: Server, seed: int) -> int:
    """A new run waiting for crowd labels (every earlier run done: only it hands out work) with
    one roll-out of FRAMES frames queued; the run's id."""
    data = Data(server)
    run_id = data.run(tiers=(("analytical", 10), ("crowd", 5)), name="marketplace run")
    data.rollout(run_id, FRAMES, "crowd", seed=seed)
    return run_id


def label_every_frame(frame) -> None:
    frame.locator("#workspace:not([hidden])").wait_for()
    frame.locator("#overlay").focus()
    for _ in range(FRAMES):
        frame.locator("#overlay").press("ArrowUp")
        frame.locator("#overlay").press("Enter")


def test_an_mturk_hit_round_trip_through_a_stand_in_of_mturk(page, market_server, stand_in):
    run_id = waiting_rollout(market_server, seed=3)
    stand_in.page_url = market_server.url(f"/label?run={run_id}")

    # The preview: the task and its instructions in the frame, nothing leased.
    page.goto(f"{stand_in.origin}/hit?assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE&hitId={HIT}")
    frame = page.frame_locator("iframe")
    frame.get_by_text("Accept the HIT").wait_for()
    assert frame.locator("#instructions").count() == 1
    screenshot(page, "marketplace-mturk-preview")

    # A forged turkSubmitTo: refused in the frame, saying why.
    page.goto(
        f"{stand_in.origin}/hit?assignmentId=3FORGED&hitId={HIT}&workerId={WORKER}"
        "&turkSubmitTo=https%3A%2F%2Fevil.example"
    )
    reason = page.frame_locator("iframe").locator("#refused-reason")
    assert "not one of MTurk's sites" in reason.inner_text()

    # Accepted: the worker labels the roll-out in MTurk's frame and submits once; the form goes
    # to the stand-in's externalSubmit with MTurk's assignmentId.
    assignment = "3STANDINASSIGNMENT000000000001"
    page.goto(f"{stand_in.origin}/hit?assignmentId={assignment}&hitId={HIT}&workerId={WORKER}")
    frame = page.frame_locator("iframe")
    label_every_frame(frame)
    assert "From Amazon Mechanical Turk" in frame.locator("#marketplace-note").inner_text()
    assert frame.locator("#whoami").inner_text() == f"mturk.{WORKER}"
    frame.locator("body").evaluate("() => window.scrollTo(0, 0)")
    page.evaluate("window.scrollTo(0, 0)")
    screenshot(page, "marketplace-mturk-labelling")
    frame.get_by_role("button", name="Submit all labels").click()
    frame.locator("#submitted").wait_for()
    page.evaluate("window.scrollTo(0, 0)")
    screenshot(page, "marketplace-mturk-submitted")
    assert len(stand_in.received) == 1
    form = stand_in.received[0]
    assert form["assignmentId"] == assignment
    assert form["labels"] == str(FRAMES) and len(form["receipt"]) == 20
    with market_server.db.session(write=False) as s:
        from backend.db.models import Assignment, MarketplaceSession

        session = s.query(MarketplaceSession).filter_by(external_id=assignment).one()
        assert session.assignment_id == form["ladderAssignment"]
        assert session.completed_at is not None
        assert s.get(Assignment, session.assignment_id).status == "submitted"

    # The HIT opened again (a reload): nothing new leased, the form offered again.
    page.goto(f"{stand_in.origin}/hit?assignmentId={assignment}&hitId={HIT}&workerId={WORKER}")
    frame = page.frame_locator("iframe")
    frame.get_by_role("button", name="Submit the HIT to MTurk").wait_for()
    assert len(stand_in.received) == 1


def test_a_prolific_participant_is_redirected_with_the_completion_code(page, market_server):
    from backend.db.marketplaces import set_completion_code

    run_id = waiting_rollout(market_server, seed=4)
    with market_server.db.session() as s:
        set_completion_code(s, run_id, "CSTANDIN42")
    landed: list[str] = []

    def prolific(route) -> None:  # the stand-in of Prolific's completion page
        landed.append(route.request.url)
        route.fulfill(status=200, content_type="text/html", body="<h1>Prolific: completed</h1>")

    page.route("https://app.prolific.com/**", prolific)
    link = f"/label?run={run_id}&PROLIFIC_PID={PID}&STUDY_ID={STUDY}&SESSION_ID={PID[:-1]}7"
    page.goto(market_server.url(link))
    label_every_frame(page)
    page.get_by_role("button", name="Submit all labels").click()
    page.wait_for_url("https://app.prolific.com/**")
    assert landed == ["https://app.prolific.com/submissions/complete?cc=CSTANDIN42"]
