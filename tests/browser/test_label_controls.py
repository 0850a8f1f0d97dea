"""The labelling page's action controls in Chromium: the rotation slider moves the way the arm
turns, 0 gives back the policy's own action (the fields hold the whole action, and say so), and
the status line never shows a count that is no longer true."""

from __future__ import annotations

import re

import numpy as np
import pytest
from browser_helpers import clamp, open_label_page, screenshot, state_of

from backend.sim import camera, robot

pytestmark = pytest.mark.browser


def palm_x(state: np.ndarray, label: list[float]) -> float:
    """Where the corrected arm's palm is on screen (u, pixels), by the Python camera."""
    r, e, t = label
    moved = state + np.array([r, e, 0.0, t])
    return float(camera.world_to_pixel(robot.arm_geometry(moved)["palm_centre"])[0])


def test_the_rotation_slider_moves_the_way_the_arm_turns(page, server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 3, "crowd", seed=31)
    frames = open_label_page(page, server, crowd)
    state = state_of(frames[0])
    slider = page.locator("#label-rot")
    box = slider.bounding_box()
    y = box["y"] + box["height"] / 2

    # A click near the slider's right end puts the arm to the right of a click near its left end.
    page.mouse.click(box["x"] + 0.9 * box["width"], y)
    right = page.evaluate("window.ladder.work.labels[0]")
    page.mouse.click(box["x"] + 0.1 * box["width"], y)
    left = page.evaluate("window.ladder.work.labels[0]")
    assert palm_x(state, right) > palm_x(state, left) + 5
    assert page.locator("#label-rot-value").inner_text().endswith("left")

    # The keyboard on the focused slider: the right arrow moves the thumb and the arm right.
    slider.focus()
    before = page.evaluate("window.ladder.work.labels[0]")
    for _ in range(20):
        page.keyboard.press("ArrowRight")
    after = page.evaluate("window.ladder.work.labels[0]")
    assert palm_x(state, after) > palm_x(state, before) + 1

    # And the overlay's own keys agree: D (right) moves the arm right, as the slider's right does.
    page.locator("#overlay").focus()
    page.keyboard.press("0")
    start = page.evaluate("window.ladder.work.labels[0]")
    page.keyboard.press("Shift+d")
    nudged = page.evaluate("window.ladder.work.labels[0]")
    assert palm_x(state, nudged) > palm_x(state, start)


def test_zero_gives_back_the_policys_own_action_and_the_fields_say_what_they_hold(
    page, server, data
):
    crowd = data.person("crowd")
    data.rollout(data.run(), 4, "crowd", seed=32)
    frames = open_label_page(page, server, crowd)
    # The fields hold the whole action of the step (the label), and are named so.
    for name in ["Base rotation this step", "Arm extension this step", "Table turn this step"]:
        assert page.get_by_label(name).count() == 1, name
    assert "correction" not in page.inner_text("#controls").lower()
    keys = page.inner_text("#controls .keys")
    assert re.search(r"0\s*back to the robot's own action", keys), keys

    pc = frames[1]["policy_control"]
    assert abs(pc[0]) + abs(pc[1]) > 1e-4  # the policy does move here
    s = state_of(frames[1])
    own = [clamp(0, s[0], pc[0]), clamp(1, s[1], pc[1]), clamp(3, s[3], pc[3])]
    page.locator("#overlay").focus()
    page.keyboard.press("Enter")  # frame 2 starts from frame 1's action
    for key in ["Shift+d", "Shift+w", "q"]:
        page.keyboard.press(key)
    assert page.evaluate("window.ladder.work.labels[1]") != pytest.approx(own, abs=1e-9)
    page.keyboard.press("0")
    assert page.evaluate("window.ladder.work.labels[1]") == pytest.approx(own, abs=1e-12)
    assert page.evaluate("window.ladder.overlay.label()") == pytest.approx(
        [own[0], own[1], pc[2], own[2]], abs=1e-12
    )


def test_the_status_line_never_shows_a_stale_count(page, server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 12, "crowd", seed=33)
    frames = open_label_page(page, server, crowd)
    n = len(frames)
    page.locator("#overlay").focus()
    for _ in range(3):
        page.keyboard.press("Enter")
    page.reload()
    page.wait_for_selector("#workspace:not([hidden])")
    assert f"3 of {n}" in page.inner_text("#status")
    page.locator("#overlay").focus()
    for _ in range(5):
        page.keyboard.press("Enter")
    assert page.locator("#progress-text").inner_text() == f"8 of {n}"
    counts = re.findall(rf"(\d+) of {n}", page.inner_text("#status"))
    assert all(int(c) == 8 for c in counts), page.inner_text("#status")


def test_the_page_fits_a_375_px_phone_and_works_from_the_keyboard(page, server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 4, "crowd", seed=34)
    page.set_viewport_size({"width": 375, "height": 800})
    frames = open_label_page(page, server, crowd)
    assert page.evaluate("document.documentElement.scrollWidth") <= 375
    box = page.locator("#overlay").bounding_box()
    assert box["x"] >= 0 and box["x"] + box["width"] <= 375
    assert abs(box["width"] - box["height"]) < 1  # square, only smaller
    page.locator("#overlay").focus()
    for _ in frames:
        page.keyboard.press("d")
        page.keyboard.press("Enter")
    assert page.evaluate("document.activeElement.id") == "submit"
    page.keyboard.press("Enter")
    page.wait_for_selector("#done:not([hidden])")
    screenshot(page, "label-phone", full_page=True)
