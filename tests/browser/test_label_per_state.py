"""The label page in Chromium for an assignment of a run labelled per state: the person labels
only the frames routed to their tier, sees the whole roll-out beside them (the viewer follows
the frame being labelled), and the submission stores and charges those frames alone."""

from __future__ import annotations

import pytest
from browser_helpers import open_label_page, screenshot
from sqlalchemy import select, update

from backend.db.frame_routes import add_frame_routes
from backend.db.models import Label, Run
from backend.db.runs import create_run, update_run_state
from backend.db.schemas import RunCreate
from backend.sim import limits

pytestmark = pytest.mark.browser

CROWD_STEPS = (2, 5, 6, 9)  # of 12: the rest went to the analytical tier or to none


def routed_run(server, data) -> tuple[int, int]:
    with server.db.session() as s:
        s.execute(update(Run).where(Run.status != "done").values(status="done"))
        spec = RunCreate(
            name="routed to people",
            tiers=[{"tier": "crowd", "demos": 4}],
            routes=["analytical"],
        )
        run_id = create_run(s, spec).id
        update_run_state(s, run_id, status="waiting_for_labels", round=1)
    rollout_id = data.rollout(run_id, 12, "crowd", seed=3)
    decisions = [
        {
            "chosen": "crowd" if t in CROWD_STEPS else ("analytical" if t % 2 else None),
            "routed": "crowd" if t in CROWD_STEPS else "analytical",
            "audited": False,
            "confidence": 0.9,
        }
        for t in range(12)
    ]
    with server.db.session() as s:
        add_frame_routes(s, run_id, rollout_id, decisions)
    return run_id, rollout_id


def test_a_person_labels_only_their_tiers_frames_with_the_rollout_beside_them(page, server, data):
    crowd, admin = data.person("crowd"), data.person("admin")
    run_id, rollout_id = routed_run(server, data)
    frames = open_label_page(page, server, crowd)
    assert [f["t"] for f in frames] == list(CROWD_STEPS)
    assert "4 frames to label, of its 12" in page.inner_text("#status")
    context = page.locator("#rollout-context")
    assert context.is_visible()
    assert page.inner_text("#context-summary") == "The whole roll-out: you label 4 of its 12 frames"
    context.locator("summary").click()
    assert "t = 2 of 12: one of yours" in page.inner_text("#context-frame")
    # Looking around: the frame before is not the person's to label.
    scrub = page.locator("#context-scrub")
    scrub.focus()
    page.keyboard.press("ArrowLeft")
    assert "t = 1 of 12: not yours" in page.inner_text("#context-frame")
    screenshot(page, "label-per-state")
    # Labelling moves the whole roll-out's viewer with it.
    page.locator("#overlay").focus()
    page.keyboard.press("ArrowUp")
    page.keyboard.press("Enter")
    assert "t = 5 of 12: one of yours" in page.inner_text("#context-frame")
    for _ in range(len(frames) - 1):
        page.keyboard.press("Enter")
    page.get_by_role("button", name="Submit all labels").click()
    page.wait_for_selector("#done:not([hidden])")
    with server.db.session(write=False) as s:
        labelled = s.scalars(
            select(Label.frame_id).where(Label.rollout_id == rollout_id, Label.tier == "crowd")
        )
        assert sorted(labelled) == sorted(f["frame_id"] for f in frames)
    costs = server.api("GET", f"/runs/{run_id}/costs", admin).json()
    assert costs["by_tier"]["crowd"]["labels"] == 4
    assert costs["by_tier"]["crowd"]["cost"] == pytest.approx(4 * 0.1 / limits.T)
