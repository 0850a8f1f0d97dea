"""The tutorial in Chromium: a virtual robot moved through the simulator by the person's
corrections, then practice frames with the simulated expert's known answers and feedback."""

from __future__ import annotations

import json
import re

import pytest
from browser_helpers import clamp, drag, ghost_palm, screenshot, sign_in
from sqlalchemy import select

from backend.db.models import KnownAnswerResponse, Person
from backend.sim import limits

pytestmark = pytest.mark.browser


def test_a_crowd_worker_does_the_tutorial_then_labels_a_whole_rollout(page, server, data):
    crowd, admin = data.person("crowd"), data.person("admin")
    run_id = data.run()
    rollout_id = data.rollout(run_id, limits.T, "crowd", seed=12)
    sign_in(page, server, crowd)
    page.get_by_role("link", name="Tutorial").first.click()
    page.wait_for_url(re.compile(r"/tutorial$"))
    page.wait_for_selector("#sim-counter:has-text('Step 0 of 100')")
    assert page.get_by_role("button", name="Continue to practice frames").is_disabled()
    start = page.evaluate("window.ladder.sim.frame.state")

    # Extend 5 mm a step (Shift+W), three steps with Enter: the simulator moves the arm by
    # exactly what was asked (it is within the bounds and the joint limits).
    page.locator("#sim-canvas").focus()
    page.keyboard.press("0")
    page.keyboard.press("Shift+w")
    for k in range(1, 4):
        page.keyboard.press("Enter")
        page.wait_for_selector(f"#sim-counter:has-text('Step {k} of 100')")
    state = page.evaluate("window.ladder.sim.frame.state")
    assert state["extension"] == pytest.approx(start["extension"] + 3 * 0.005, abs=1e-9)
    assert state["rotation"] == pytest.approx(start["rotation"], abs=1e-9)
    # A sideways drag turns it: the next step rotates the arm.
    drag_from = ghost_palm(page, "window.ladder.sim.overlay")
    drag(page, drag_from, (drag_from[0] + 3 * 10, drag_from[1]), steps=10)
    page.get_by_role("button", name="Move the robot").click()
    page.wait_for_selector("#sim-counter:has-text('Step 4 of 100')")
    turned = page.evaluate("window.ladder.sim.frame.state")
    assert abs(turned["rotation"] - state["rotation"]) > 0.02
    screenshot(page, "tutorial-virtual-robot")

    page.get_by_role("button", name="Continue to practice frames").click()
    page.wait_for_selector("#practice-counter:has-text('Practice frame 1 of')", timeout=60_000)
    total = int(page.inner_text("#practice-counter").rsplit(" ", 1)[1])
    assert total >= 3
    assert "simulated expert" in page.inner_text("#practice-part")
    page.locator("#practice-canvas").focus()
    verdicts = []
    for i in range(total):
        page.wait_for_selector(f"#practice-counter:has-text('Practice frame {i + 1} of')")
        for key in ["w", "w", "d"] if i % 2 else ["Shift+w", "Shift+w"]:
            page.keyboard.press(key)
        page.keyboard.press("Enter")
        page.wait_for_selector("#feedback:not([hidden])")
        verdict = page.inner_text("#feedback-verdict")
        assert verdict.startswith(("Agreed with the simulated expert", "Not quite"))
        verdicts.append(verdict.startswith("Agreed"))
        assert page.inner_text("#fb-exp-ext").endswith("mm")
        if i == 0:
            screenshot(page, "tutorial-practice-feedback")
            page.set_viewport_size({"width": 768, "height": 1024})
            screenshot(page, "tutorial-tablet", full_page=True)
            page.set_viewport_size({"width": 1280, "height": 800})
        page.keyboard.press("Enter")
    page.wait_for_selector("#finish-part:not([hidden])")
    finish = page.inner_text("#finish-text")
    assert f"on {sum(verdicts)} of {total} practice frames" in finish
    screenshot(page, "tutorial-finished")

    # Every answer was recorded as practice, none as real work.
    with server.db.session(write=False) as s:
        person = s.scalars(select(Person).where(Person.username == crowd)).one()
        rows = s.scalars(
            select(KnownAnswerResponse).where(KnownAnswerResponse.person_id == person.id)
        ).all()
    assert len(rows) == total and {r.context for r in rows} == {"tutorial"}
    assert sum(r.agrees for r in rows) == sum(verdicts)

    # Then real work: the whole roll-out, a drag on the first frame and the keyboard for the rest.
    page.get_by_role("link", name="Start labelling").click()
    page.wait_for_url(re.compile(r"/label$"))
    page.wait_for_selector("#workspace:not([hidden])")
    frames = page.evaluate("window.ladder.work.assignment.frames")
    start = ghost_palm(page)
    drag(page, start, (start[0] - 4 * 10, start[1]), steps=10)
    dragged = page.evaluate("window.ladder.work.labels[0]")
    page.locator("#overlay").focus()
    for i in range(len(frames)):
        if i % 10 == 5:
            page.keyboard.press("ArrowUp")
        page.keyboard.press("Enter")
    labels = page.evaluate("window.ladder.work.labels")
    page.keyboard.press("Enter")  # focus is on Submit after the last frame
    page.wait_for_selector("#done:not([hidden])")
    r = server.api("GET", f"/runs/{run_id}/dataset?tier=crowd&format=jsonl", admin)
    rows = {row["frame_id"]: row for row in map(json.loads, r.text.splitlines())}
    assert len(rows) == limits.T and {row["labeller"] for row in rows.values()} == {crowd}
    assert {row["rollout_id"] for row in rows.values()} == {rollout_id}
    first = rows[frames[0]["frame_id"]]["control"]
    assert [first[0], first[1], first[3]] == pytest.approx(dragged, abs=1e-12)
    assert labels[0] == dragged
    for f, label in zip(frames, labels, strict=True):
        if f["frame_id"] in rows:
            expected = [label[0], label[1], f["policy_control"][2], label[2]]
            assert rows[f["frame_id"]]["control"] == pytest.approx(expected, abs=1e-12)
    costs = server.api("GET", f"/runs/{run_id}/costs", admin).json()
    assert costs["by_tier"]["crowd"] == {"labels": limits.T, "demos": 1, "cost": pytest.approx(0.1)}


def test_each_practice_frame_starts_from_its_own_action_not_the_last_answer(page, server, data):
    crowd = data.person("crowd")
    sign_in(page, server, crowd, next_path="/tutorial")
    page.wait_for_selector("#sim-counter:has-text('Step 0 of 100')")
    page.locator("#sim-canvas").focus()
    for k in range(1, 4):
        page.keyboard.press("Enter")
        page.wait_for_selector(f"#sim-counter:has-text('Step {k} of 100')")
    page.get_by_role("button", name="Continue to practice frames").click()
    page.wait_for_selector("#practice-counter:has-text('Practice frame 1 of')", timeout=60_000)
    items = page.evaluate("window.ladder.practice.items")
    assert len(items) >= 2

    def own_start(item) -> list[float]:
        s = [item["state"][n] for n in limits.CONTROL_NAMES]
        pc = item["policy_control"]
        return [clamp(0, s[0], pc[0]), clamp(1, s[1], pc[1]), clamp(3, s[3], pc[3])]

    assert page.evaluate("window.ladder.practice.overlay.correction") == pytest.approx(
        own_start(items[0]), abs=1e-12
    )
    # A far-off answer on frame 1 (turned and extended to the bounds) is not frame 2's start.
    page.locator("#practice-canvas").focus()
    for key in ["Shift+a", "Shift+a", "Shift+a", "Shift+w", "Shift+w", "Shift+q"]:
        page.keyboard.press(key)
    answer = page.evaluate("window.ladder.practice.overlay.correction")
    assert answer != pytest.approx(own_start(items[1]), abs=1e-6)
    page.keyboard.press("Enter")
    page.wait_for_selector("#feedback:not([hidden])")
    page.keyboard.press("Enter")
    page.wait_for_selector("#practice-counter:has-text('Practice frame 2 of')")
    assert page.evaluate("window.ladder.practice.overlay.correction") == pytest.approx(
        own_start(items[1]), abs=1e-12
    )
    assert page.evaluate("window.ladder.practice.overlay.correction") != pytest.approx(
        answer, abs=1e-6
    )
