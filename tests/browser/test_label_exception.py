"""Correction by exception on the labelling page, in Chromium, from the keyboard alone: Space
plays the roll-out, a correction holds for the frames after it until the next mark, 0 says the
robot is right from there, I blends between two corrections, N jumps to the next frame to check,
Z undoes and Shift+Z redoes; what is stored through the API is exactly what the page filled in."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from browser_helpers import clamp, open_label_page, screenshot, state_of

pytestmark = pytest.mark.browser

KEY_EXT = 0.001  # one W / S press (controls.js KEY_STEP)


def same(a, b) -> bool:
    """Lists of actions equal to within 1e-12."""
    return np.shape(a) == np.shape(b) and bool(np.allclose(a, b, rtol=0, atol=1e-12))


def labels(page) -> list[list[float]]:
    return page.evaluate("window.ladder.work.labels")


def index(page) -> int:
    return page.evaluate("window.ladder.work.index")


def own(frame: dict) -> list[float]:
    """The robot's own action as the page holds it, inside the frame's bounds."""
    pc, s = frame["policy_control"], state_of(frame)
    return [clamp(0, s[0], pc[0]), clamp(1, s[1], pc[1]), clamp(3, s[3], pc[3])]


def fitted(frame: dict, value: list[float]) -> list[float]:
    s = state_of(frame)
    return [clamp(0, s[0], value[0]), clamp(1, s[1], value[1]), clamp(3, s[3], value[2])]


def wait_until(predicate, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.02)


def extension_key(frame: dict) -> tuple[str, float]:
    """W or S, whichever moves this frame's extension away from the robot's own (with room)."""
    return ("s", -KEY_EXT) if frame["policy_control"][1] > 0 else ("w", KEY_EXT)


def test_play_stop_correct_accept_and_submit_store_what_the_page_filled_in(page, server, data):
    crowd, admin = data.person("crowd"), data.person("admin")
    run_id = data.run()
    rollout_id = data.rollout(run_id, 30, "crowd", seed=41)
    frames = open_label_page(page, server, crowd)
    n = len(frames)
    page.locator("#overlay").focus()
    # Nothing marked: every frame is the robot's own action.
    assert same(labels(page), [own(f) for f in frames])

    # Space plays; frames played past count as labelled; Space again stops.
    page.keyboard.press(" ")
    assert page.evaluate("window.ladder.playing")
    wait_until(lambda: index(page) >= 6)
    page.keyboard.press(" ")
    assert not page.evaluate("window.ladder.playing")
    stopped = index(page)
    done = page.evaluate("window.ladder.work.done")
    assert all(done[:stopped]) and not any(done[stopped + 1 :])
    # Back to frame 6 with ",", then a correction there: it holds until the next mark.
    for _ in range(stopped - 5):
        page.keyboard.press(",")
    assert index(page) == 5
    key, delta = extension_key(frames[5])
    for _ in range(3):
        page.keyboard.press(key)
    start = own(frames[5])
    corrected = fitted(frames[5], [start[0], start[1] + 3 * delta, start[2]])
    got = labels(page)
    assert got[5] == pytest.approx(corrected, abs=1e-12)
    assert same(got[6:], [fitted(f, corrected) for f in frames[6:]])
    assert same(got[:5], [own(f) for f in frames[:5]])
    assert "set on this frame" in page.inner_text("#frame-source")

    # Frame 12: "the robot is right from here" (0): from there on, the robot's own again.
    for _ in range(6):
        page.keyboard.press(".")
    assert index(page) == 11
    assert "carried over" in page.inner_text("#frame-source")
    page.keyboard.press("0")
    got = labels(page)
    assert same(got[6:11], [fitted(f, corrected) for f in frames[6:11]])
    assert same(got[11:], [own(f) for f in frames[11:]])

    # Undo takes the accept back (the correction carries on again); redo puts it back.
    page.keyboard.press("z")
    assert same(labels(page)[11:], [fitted(f, corrected) for f in frames[11:]])
    page.keyboard.press("Shift+Z")
    assert same(labels(page)[11:], [own(f) for f in frames[11:]])
    screenshot(page, "label-exception")

    # N: the next frame not seen yet (played or stepped past, or judged with 0: frames 1-12).
    done = page.evaluate("window.ladder.work.done")
    assert all(done[:12]) and not any(done[12:])
    page.keyboard.press("n")
    assert index(page) == 12
    assert "not seen yet" in page.inner_text("#status")

    # Play to the end: every frame labelled, Submit not pressed by a stray Space; Enter goes
    # there and Enter submits.
    page.keyboard.press(" ")
    wait_until(lambda: not page.evaluate("window.ladder.playing"))
    assert page.locator("#progress-text").inner_text() == f"{n} of {n}"
    assert page.evaluate("document.activeElement.id") != "submit"
    expected = labels(page)
    page.keyboard.press("Enter")
    assert page.evaluate("document.activeElement.id") == "submit"
    page.keyboard.press("Enter")
    page.wait_for_selector("#done:not([hidden])")

    r = server.api("GET", f"/runs/{run_id}/dataset?tier=crowd&format=jsonl", admin)
    stored = {
        row["frame_id"]: row["control"]
        for row in map(json.loads, r.text.splitlines())
        if row["rollout_id"] == rollout_id
    }
    for i, f in enumerate(frames):
        r_, e_, t_ = expected[i]
        assert stored[f["frame_id"]] == pytest.approx(
            [r_, e_, f["policy_control"][2], t_], abs=1e-12
        ), f"frame {i + 1}"


def test_blend_fills_the_frames_between_two_corrections_in_a_straight_line(page, server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 12, "crowd", seed=42)
    frames = open_label_page(page, server, crowd)
    page.locator("#overlay").focus()
    # Corrections on frames 2 and 8: extension nudged there, nothing in between.
    page.keyboard.press(".")
    key, delta = extension_key(frames[1])
    page.keyboard.press(key)
    a = labels(page)[1]
    for _ in range(6):
        page.keyboard.press(".")
    for _ in range(4):
        page.keyboard.press(key)
    b = labels(page)[7]
    assert labels(page)[4] == pytest.approx(fitted(frames[4], a), abs=1e-12)  # carried
    page.keyboard.press("i")
    assert page.get_by_role("button", name="Between marks: blend").count() == 1
    got = labels(page)
    for i in range(2, 7):
        f = (i - 1) / 6
        line = [x + (y - x) * f for x, y in zip(a, b, strict=True)]
        assert got[i] == pytest.approx(fitted(frames[i], line), abs=1e-12), f"frame {i + 1}"
    page.keyboard.press("i")
    assert labels(page)[4] == pytest.approx(fitted(frames[4], a), abs=1e-12)


def test_a_reload_keeps_the_marks_and_the_player_works_at_375_px(page, server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 10, "crowd", seed=43)
    page.set_viewport_size({"width": 375, "height": 800})
    frames = open_label_page(page, server, crowd)
    assert page.evaluate("document.documentElement.scrollWidth") <= 375
    for sel in ["#play", "#accept", "#attention", "#unsure", "#undo", "#timeline"]:
        box = page.locator(sel).bounding_box()
        assert box and box["x"] >= 0 and box["x"] + box["width"] <= 375, sel
    page.locator("#overlay").focus()
    page.keyboard.press(".")
    page.keyboard.press(".")
    key, _ = extension_key(frames[2])
    page.keyboard.press(key)
    before = labels(page)
    page.reload()
    page.wait_for_selector("#workspace:not([hidden])")
    assert same(labels(page), before)
    assert page.evaluate("window.ladder.work.marks[2].kind") == "set"
    # The buttons do what the keys do: Play from the keyboard (Tab to it, Enter).
    page.locator("#play").focus()
    page.keyboard.press("Enter")
    assert page.evaluate("window.ladder.playing")
    wait_until(lambda: not page.evaluate("window.ladder.playing"))
    assert page.locator("#progress-text").inner_text() == f"{len(frames)} of {len(frames)}"
    screenshot(page, "label-exception-phone", full_page=True)
