"""Leases are never stranded (issue 13, bug 3): a second device of the same person gets the same
roll-out back, not a second one, and "Return this roll-out" puts it back in the queue at once,
charging nothing."""

from __future__ import annotations

import pytest
from browser_helpers import open_label_page, screenshot

pytestmark = pytest.mark.browser

VIEWPORT = {"width": 1280, "height": 800}


def test_a_second_device_resumes_the_same_rollout_and_return_gives_it_back(
    page, browser, server, data
):
    crowd, other, admin = data.person("crowd"), data.person("crowd"), data.person("admin")
    run_id = data.run()
    first = data.rollout(run_id, 6, "crowd", seed=21)
    second = data.rollout(run_id, 6, "crowd", seed=22)
    frames = open_label_page(page, server, crowd)
    held = page.evaluate("window.ladder.work.assignment")
    assert held["rollout_id"] == first
    page.locator("#overlay").focus()
    for key in ("d", "Enter", "w", "Enter"):
        page.keyboard.press(key)

    # The same person on another device (its own browser, no draft there): the same roll-out,
    # said so, not a second one.
    device = browser.new_context(viewport=VIEWPORT)
    device.set_default_timeout(30_000)
    try:
        tablet = device.new_page()
        again = open_label_page(tablet, server, crowd)
        assert (
            tablet.evaluate("window.ladder.work.assignment.assignment_id") == held["assignment_id"]
        )
        assert [f["frame_id"] for f in again] == [f["frame_id"] for f in frames]
        assert "already reserved for you" in tablet.inner_text("#status")
        # The other roll-out is still there for someone else.
        other_take = server.api("POST", "/assignments", other)
        assert other_take.status_code == 201 and other_take.json()["rollout_id"] == second
        server.api(
            "POST", f"/assignments/{other_take.json()['assignment_id']}/release", other
        ).raise_for_status()

        # Return it from the first device: asked first (labels would be dropped), kept on "Keep
        # labelling", returned on "Return it".
        page.get_by_role("button", name="Return this roll-out").click()
        confirm = page.locator("#return-confirm")
        assert confirm.is_visible()
        assert f"Return roll-out {first} to the queue?" in confirm.inner_text()
        assert "The 2 frames you labelled will be dropped" in confirm.inner_text()
        screenshot(page, "label-return")
        page.get_by_role("button", name="Keep labelling").click()
        assert not confirm.is_visible() and page.locator("#workspace").is_visible()
        page.get_by_role("button", name="Return this roll-out").click()
        page.get_by_role("button", name="Return it").click()
        page.wait_for_selector("#released:not([hidden])")
        assert f"You returned roll-out {first}: it has gone back to the queue" in page.inner_text(
            "#released-text"
        )
        assert not page.locator("#workspace").is_visible()
        assert (
            page.evaluate("Object.keys(localStorage).filter(k => k.includes('label-draft'))") == []
        )
        # The other device hears it from the server at its next renewal.
        tablet.wait_for_selector("#expired:not([hidden])", timeout=15_000)
        tablet.close()
    finally:
        device.close()

    # Back in the queue at once, and nothing charged.
    assert server.api("GET", "/assignments/current", crowd).status_code == 204
    taken = server.api("POST", "/assignments", other)
    assert taken.status_code == 201 and taken.json()["rollout_id"] == first
    costs = server.api("GET", f"/runs/{run_id}/costs", admin).json()
    assert costs["total"] == 0
    # "Get a new roll-out" asks for work again: the other roll-out is the one left.
    page.get_by_role("button", name="Get a new roll-out").click()
    page.wait_for_selector("#workspace:not([hidden])")
    assert page.evaluate("window.ladder.work.assignment.rollout_id") == second
