"""The overlay's geometry and controls in Chromium: the arm drawn where the simulator puts it, the
per-step bounds enforced, every control labelled and reachable by keyboard."""

from __future__ import annotations

import math

import numpy as np
import pytest
from browser_helpers import (
    clamp,
    drag,
    ghost_palm,
    open_label_page,
    rightward_sign,
    screenshot,
    state_of,
)

from backend.sim import camera, limits, robot

pytestmark = pytest.mark.browser


def test_the_page_draws_the_arm_where_the_simulator_puts_it(page, server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 3, "crowd", seed=20)
    open_label_page(page, server, crowd)
    rng = np.random.default_rng(0)
    lo, hi = limits.JOINT_LIMITS[:, 0], limits.JOINT_LIMITS[:, 1]
    states = rng.uniform(lo, hi, size=(25, 4))
    named = [dict(zip(limits.CONTROL_NAMES, map(float, s), strict=True)) for s in states]
    js = page.evaluate(
        "states => states.map(s => { const g = window.ladder.overlay.geom; const a = g.arm(s);"
        " return {...a, pixel: g.toPixel(a.palmCentre)}; })",
        named,
    )
    for state, arm in zip(states, js, strict=True):
        py = robot.arm_geometry(state)
        assert arm["palmCentre"] == pytest.approx(py["palm_centre"].tolist(), abs=1e-12)
        assert arm["gripperCentre"] == pytest.approx(py["gripper_centre"].tolist(), abs=1e-12)
        assert np.allclose(arm["shaft"], py["shaft"], atol=1e-12)
        assert np.allclose(arm["palm"], py["palm"], atol=1e-12)
        assert np.allclose(arm["fingers"], py["fingers"], atol=1e-12)
        pixel = camera.world_to_pixel(py["palm_centre"]).tolist()
        assert arm["pixel"] == pytest.approx(pixel, abs=1e-9)

    # The pink ghost is painted where the corrected arm's fingers are (turned well away from the
    # arm as it is, so the two do not overlap).
    page.locator("#overlay").focus()
    page.evaluate("window.ladder.overlay.setCorrection([0, 0, 0])")  # from the arm as it is
    for _ in range(3):
        page.keyboard.press("Shift+d")
    frame = page.evaluate("window.ladder.work.assignment.frames[0]")
    label = page.evaluate("window.ladder.overlay.label()")
    state = np.array([frame["state"][n] for n in limits.CONTROL_NAMES])
    ghost = np.clip(state + np.array(label), lo, hi)
    canvas_px = page.evaluate("document.getElementById('overlay').width") / limits.IMAGE_SIZE
    for finger in robot.arm_geometry(ghost)["fingers"]:
        u, v = camera.world_to_pixel(finger.mean(axis=0))
        r, g, b, _ = page.evaluate(
            "([x, y]) => Array.from(document.getElementById('overlay').getContext('2d')"
            ".getImageData(x, y, 1, 1).data)",
            [int((u + 0.5) * canvas_px), int((v + 0.5) * canvas_px)],
        )
        assert r > g + 40 and b > g, (r, g, b)  # pink over whatever is underneath


def test_corrections_stop_at_the_per_step_bounds(page, server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 3, "crowd", seed=21)
    frames = open_label_page(page, server, crowd)
    rot_bound, ext_bound = limits.STEP_BOUNDS[:2]
    slider = page.locator("#label-rot")
    assert float(slider.get_attribute("max")) == pytest.approx(math.degrees(rot_bound))
    assert float(page.locator("#label-ext").get_attribute("max")) == pytest.approx(ext_bound * 1e3)
    page.locator("#overlay").focus()
    page.keyboard.press("0")
    for _ in range(10):  # 50 degrees and 50 mm asked for: only the bounds are given
        page.keyboard.press("Shift+a")
        page.keyboard.press("Shift+w")
    rotation, extension, _ = page.evaluate("window.ladder.work.labels[0]")
    state = state_of(frames[0])
    left = -rightward_sign(state)
    assert rotation == pytest.approx(clamp(0, state[0], left * 10 * rot_bound))
    assert extension == pytest.approx(clamp(1, state[1], 10 * ext_bound))
    assert abs(rotation) > 0.5 * rot_bound and extension > 0
    assert page.locator("#label-ext-value").inner_text() == f"+{extension * 1e3:.1f} mm"
    # A far drag sideways is clamped the same way.
    start = ghost_palm(page)
    drag(page, start, (start[0] + 12 * 29, start[1]), steps=29)
    rotation_after, _, _ = page.evaluate("window.ladder.work.labels[0]")
    assert abs(rotation_after) <= rot_bound + 1e-12 and np.sign(rotation_after) != np.sign(rotation)
    screenshot(page, "label-at-bounds")


def test_every_control_is_labelled_and_reachable_by_keyboard(page, server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 2, "crowd", seed=22)
    open_label_page(page, server, crowd)
    unlabelled = page.evaluate(
        """Array.from(document.querySelectorAll('main input, main button, main canvas'))
        .filter(el => el.offsetParent !== null)
        .filter(el => !((el.labels && el.labels.length) || el.getAttribute('aria-label')
                        || (el.tagName === 'BUTTON' && el.textContent.trim())))
        .map(el => el.id || el.outerHTML.slice(0, 60))"""
    )
    assert unlabelled == []
    page.locator("#main").focus()
    reached = []
    for _ in range(20):
        page.keyboard.press("Tab")
        reached.append(page.evaluate("document.activeElement.id"))
    for wanted in ["overlay", "prev", "next", "scrub", "label-rot", "label-ext", "label-turn"]:
        if wanted == "prev":
            continue  # disabled on the first frame
        assert wanted in reached, (wanted, reached)
