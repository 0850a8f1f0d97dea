"""Seeing what you correct, in Chromium: V (or the button) zooms on the arm and the goal with the
whole frame inset, and a drag there is finer by as much as the zoom; a sideways drag near the
base is no coarser than one at the palm; Shift makes a drag five times finer; the action's cue
is drawn on the frame."""

from __future__ import annotations

import numpy as np
import pytest
from browser_helpers import client_of_world, drag, open_label_page, screenshot, state_of

from backend.sim import camera, limits, robot

pytestmark = pytest.mark.browser


def label0(page) -> list[float]:
    return page.evaluate("window.ladder.work.labels[0]")


def reset(page) -> None:
    """Frame 1 back to the arm as it is (a zero action), so each drag starts from the same."""
    page.evaluate("window.ladder.overlay.setCorrection([0, 0, 0])")


def extension_drag(page, frame: dict, pixels: float, shift: bool = False) -> float:
    """Drag `pixels` (CSS) along the arm from the palm, away from the nearer joint limit; the
    extension it gave."""
    reset(page)
    state = state_of(frame)
    g = robot.arm_geometry(state)
    way = -1.0 if state[1] > np.mean(limits.JOINT_LIMITS[1]) else 1.0
    palm = client_of_world(page, g["palm_centre"])
    along = client_of_world(page, g["palm_centre"] + way * 0.02 * g["direction"]) - palm
    drag(page, palm, palm + pixels * along / np.linalg.norm(along), shift=shift)
    return label0(page)[1]


def test_zoom_shows_the_arm_and_goal_larger_and_makes_drags_finer(page, server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 3, "crowd", seed=51)
    frames = open_label_page(page, server, crowd)
    state = state_of(frames[0])
    whole = extension_drag(page, frames[0], 20)

    page.locator("#overlay").focus()
    page.keyboard.press("v")
    assert page.get_by_role("button", name="Whole frame").get_attribute("aria-pressed") == "true"
    view = page.evaluate("window.ladder.overlay.view")
    assert view["size"] <= limits.IMAGE_SIZE / 2.5  # at least 2.5x as large
    # The arm's palm is in the view, and the goal too when near it (else the inset shows it).
    palm = camera.world_to_pixel(robot.arm_geometry(state)["palm_centre"])
    goal = page.evaluate("window.ladder.overlay.goalPixel()")
    assert goal is not None
    near = max(abs(palm[0] - goal[0]), abs(palm[1] - goal[1])) < 50
    for u, v in [palm, goal] if near else [palm]:
        assert view["x0"] <= u <= view["x0"] + view["size"]
        assert view["y0"] <= v <= view["y0"] + view["size"]
    zoom = limits.IMAGE_SIZE / view["size"]
    reset(page)
    screenshot(page, "label-zoomed")
    # The same 20 px drag moves the arm by 1/zoom as much (the palm follows the pointer finer).
    zoomed = extension_drag(page, frames[0], 20)
    assert abs(zoomed) == pytest.approx(abs(whole) / zoom, rel=0.1)
    # Remembered: a reload keeps the zoom; V again shows the whole frame.
    page.reload()
    page.wait_for_selector("#workspace:not([hidden])")
    assert page.evaluate("window.ladder.overlay.zoom") is True
    page.locator("#overlay").focus()
    page.keyboard.press("v")
    assert page.evaluate("window.ladder.overlay.view.size") == limits.IMAGE_SIZE


def test_fine_drags_shift_and_near_the_base(page, server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 3, "crowd", seed=52)
    frames = open_label_page(page, server, crowd)
    state = state_of(frames[0])
    # Shift: a fifth of the pointer's travel.
    plain = extension_drag(page, frames[0], 20)
    fine = extension_drag(page, frames[0], 20, shift=True)
    assert abs(fine) == pytest.approx(abs(plain) / 5, rel=0.1)

    # Sideways 20 px at the palm, and 20 px near the base: no more rotation near the base.
    g = robot.arm_geometry(state)
    base = np.asarray(limits.ARM_BASE)
    turns = []
    for where in (g["palm_centre"], base + 0.3 * (g["palm_centre"] - base)):
        reset(page)
        start = client_of_world(page, where)
        side = client_of_world(page, where + 0.01 * g["lateral"]) - start
        drag(page, start, start + 20 * side / np.linalg.norm(side))
        turns.append(abs(label0(page)[0]))
    at_palm, near_base = turns
    assert at_palm > 0.01
    assert near_base <= at_palm * 1.05


def test_the_cue_says_the_action_in_millimetres_and_degrees(page, server, data):
    crowd = data.person("crowd")
    data.rollout(data.run(), 3, "crowd", seed=53)
    frames = open_label_page(page, server, crowd)
    page.evaluate("window.ladder.overlay.setCorrection([0, 0.005, 0])")
    cue = page.locator("[data-cue=extension]")
    assert cue.locator("[data-cue-value]").inner_text() == "+5.0 mm"
    # The pink bar runs from the middle (no move) a quarter of the way (5 of ±10 mm).
    bar = cue.locator(".cue-bar").bounding_box()
    s = cue.locator(".cue-set").bounding_box()
    assert s["x"] == pytest.approx(bar["x"] + bar["width"] / 2, abs=1.5)
    assert s["width"] == pytest.approx(bar["width"] / 4, abs=1.5)
    page.locator("#overlay").focus()
    page.keyboard.press("Shift+s")  # -5 mm
    assert cue.locator("[data-cue-value]").inner_text() == "+0.0 mm"
    rotation = page.locator("[data-cue=rotation] [data-cue-value]").inner_text()
    assert rotation.endswith("°")
    assert frames  # a roll-out was shown
