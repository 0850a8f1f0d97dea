"""The labelling page in Chromium: drag and keyboard corrections, carried-over starting values,
scrubbing back, one submit; the labels come back through the API with the values given, in the
labeller's tier, charged once. Drafts survive a reload; expired leases and empty queues are said
plainly."""

from __future__ import annotations

import math

import numpy as np
import pytest
from browser_helpers import (
    clamp,
    client_of_world,
    drag,
    open_label_page,
    rightward_sign,
    screenshot,
    sign_in,
    state_of,
)

from backend.sim import camera, limits, robot

pytestmark = pytest.mark.browser

DEG = math.pi / 180
KEY_ROT = 1 * DEG  # one arrow press (controls.js KEY_STEP)
KEY_EXT = 0.001
KEY_TURN = 1 * DEG  # one Q / E press
GAIN = 0.2  # overlay.js EXTENSION_DRAG_GAIN


class Expected:
    """The labels the page should produce, computed beside it from the same actions."""

    def __init__(self, frames: list[dict]):
        self.frames = frames
        self.labels: list[list[float] | None] = [None] * len(frames)
        self.accepted: set[int] = set()  # frames where 0 said "the robot is right from here"

    def accept(self, i: int) -> None:
        self.accepted.add(i)
        self.labels[i] = None
        self.start(i)

    def start(self, i: int) -> list[float]:
        if self.labels[i] is not None:
            return self.labels[i]
        j = next((j for j in range(i - 1, -1, -1) if self.labels[j]), None)
        pc = self.frames[i]["policy_control"]
        # The previous frame's action carries over, unless it was "the robot is right".
        prev = None if j is None or j in self.accepted else self.labels[j]
        if i in self.accepted:
            prev = None
        base = prev or [pc[0], pc[1], pc[3]]
        s = state_of(self.frames[i])
        self.labels[i] = [clamp(0, s[0], base[0]), clamp(1, s[1], base[1]), clamp(3, s[3], base[2])]
        return self.labels[i]

    def key(self, i: int, key: str, times: int = 1) -> None:
        s = state_of(self.frames[i])
        self.start(i)
        self.accepted.discard(i)  # a correction here replaces "the robot is right"
        for _ in range(times):
            r, e, t = self.start(i)
            f = 5 if key.startswith("Shift+") else 1
            k = key.removeprefix("Shift+")
            if k in ("ArrowRight", "d"):
                r += rightward_sign(s) * KEY_ROT * f
            elif k in ("ArrowLeft", "a"):
                r -= rightward_sign(s) * KEY_ROT * f
            elif k in ("ArrowUp", "w"):
                e += KEY_EXT * f
            elif k in ("ArrowDown", "s"):
                e -= KEY_EXT * f
            elif k == "q":
                t += KEY_TURN * f
            elif k == "e":
                t -= KEY_TURN * f
            self.labels[i] = [clamp(0, s[0], r), clamp(1, s[1], e), clamp(3, s[3], t)]

    def control(self, i: int) -> list[float]:
        return stored_control(self.labels[i], self.frames[i])


def stored_control(correction: list[float], frame: dict) -> list[float]:
    """The label a page's correction [rotation, extension, turntable] is stored as: the person's
    three components, the policy's own gripper."""
    r, e, t = correction
    return [r, e, frame["policy_control"][2], t]


def page_label(page, i: int) -> list[float]:
    return page.evaluate(f"window.ladder.work.labels[{i}]")


def world_of_client(page, x: float, y: float) -> np.ndarray:
    """Client (CSS) pixels -> world metres through the Python camera (not the page's code)."""
    box = page.locator("#overlay").bounding_box()
    u = (x - box["x"]) / box["width"] * limits.IMAGE_SIZE - 0.5
    v = (y - box["y"]) / box["height"] * limits.IMAGE_SIZE - 0.5
    return camera.pixel_to_world(np.array([u, v]))


def dataset(server, run_id: int, tier: str, admin: str) -> dict[int, dict]:
    import json

    r = server.api("GET", f"/runs/{run_id}/dataset?tier={tier}&format=jsonl", admin)
    assert r.status_code == 200, r.text
    rows = [json.loads(line) for line in r.text.splitlines() if line.strip()]
    return {row["frame_id"]: row for row in rows}


def test_crowd_worker_labels_a_whole_rollout_with_mouse_and_keyboard(page, server, data):
    crowd, admin = data.person("crowd"), data.person("admin")
    run_id = data.run()
    rollout_id = data.rollout(run_id, limits.T, "crowd", seed=3)
    frames = open_label_page(page, server, crowd)
    n = len(frames)
    assert n >= limits.T
    expected = Expected(frames)
    assert page.locator("#counter").inner_text() == f"Frame 1 of {n}"
    # 2x the native size at least.
    box = page.locator("#overlay").bounding_box()
    assert box["width"] >= 2 * limits.IMAGE_SIZE and box["height"] >= 2 * limits.IMAGE_SIZE

    # Frame 1 starts from the policy's own control.
    assert page_label(page, 0) == pytest.approx(expected.start(0), abs=1e-12)

    # Mouse: drag along the arm from the ghost's palm (outwards, or back if the policy already
    # extends): the palm moves GAIN x the pointer's travel along the arm.
    r0, e0, t0 = expected.start(0)
    s0 = state_of(frames[0])
    geometry = robot.arm_geometry(s0 + np.array([r0, e0, 0, 0]))
    sign = 1.0 if e0 <= 0 else -1.0
    palm = client_of_world(page, geometry["palm_centre"])
    ahead = client_of_world(page, geometry["palm_centre"] + sign * 0.05 * geometry["direction"])
    unit = np.subtract(ahead, palm) / np.linalg.norm(np.subtract(ahead, palm))
    end = np.add(palm, 24 * unit)
    drag(page, palm, end)
    travel = world_of_client(page, *end) - world_of_client(page, *palm)
    dr = float(np.dot(travel, geometry["direction"]))
    expected.labels[0] = [r0, clamp(1, s0[1], e0 + GAIN * dr), t0]
    # Within a micrometre (the browser rounds pointer positions); then the page's exact value
    # is the reference the keyboard steps below build on.
    assert page_label(page, 0) == pytest.approx(expected.labels[0], abs=1e-6)
    expected.labels[0] = page_label(page, 0)
    assert abs(expected.labels[0][1] - e0) > 0.003  # it really moved

    # Mouse: drag sideways from the palm: the ghost turns by the sideways travel over the palm's
    # distance from the base (its palm follows the pointer; nearer the base is no coarser).
    ghost = robot.arm_geometry(s0 + np.array([*expected.labels[0][:2], 0, 0]))
    p0 = client_of_world(page, ghost["palm_centre"])
    side = client_of_world(page, ghost["palm_centre"] + 0.03 * ghost["lateral"])
    drag(page, p0, side)
    base = np.asarray(limits.ARM_BASE)
    travel = world_of_client(page, *side) - world_of_client(page, *p0)
    radius = float(np.linalg.norm(ghost["palm_centre"] - base))
    swept = float(np.dot(travel, ghost["lateral"])) / radius
    expected.labels[0][0] = clamp(0, s0[0], expected.labels[0][0] + swept)
    assert page_label(page, 0) == pytest.approx(expected.labels[0], abs=1e-6)
    expected.labels[0] = page_label(page, 0)
    assert abs(expected.labels[0][0] - r0) > 2 * DEG
    shown = page.locator("#label-rot-value").inner_text()
    r = expected.labels[0][0]
    assert shown.startswith(f"{'+' if r >= 0 else '−'}{abs(r) / DEG:.1f}°")
    # In words too: which way this turns the arm on screen.
    assert shown.endswith("right" if r * rightward_sign(s0) > 0 else "left")
    screenshot(page, "label-dragged")

    # Keyboard for the rest: Enter moves on (carrying the correction over), arrows and WASD
    # correct, Shift for five times the step.
    page.locator("#overlay").focus()
    plan = {
        1: [("ArrowRight", 3)],
        9: [("w", 2)],
        30: [("Shift+ArrowLeft", 1)],
        60: [("s", 4), ("d", 1)],
        70: [("q", 2), ("Shift+e", 1)],
    }
    for i in range(n):
        expected.start(i)
        for key, times in plan.get(i, []):
            for _ in range(times):
                page.keyboard.press(key)
            expected.key(i, key, times)
        assert page_label(page, i) == pytest.approx(expected.labels[i], abs=1e-9), f"frame {i + 1}"
        page.keyboard.press("Enter")
        if i < n - 1:
            assert page.locator("#counter").inner_text().startswith(f"Frame {i + 2} of {n}")
    assert page.locator("#progress-text").inner_text() == f"{n} of {n}"
    assert page.evaluate("document.activeElement.id") == "submit"

    # Scrub back to frame 5 and change it; the frames after it keep their values.
    page.locator("#scrub").fill("4")
    assert page.locator("#counter").inner_text().startswith(f"Frame 5 of {n}")
    page.locator("#overlay").focus()
    for _ in range(3):
        page.keyboard.press("a")
    expected.key(4, "a", 3)
    page.keyboard.press("Shift+Enter")  # back one more, then forward again
    assert page.locator("#counter").inner_text().startswith(f"Frame 4 of {n}")
    page.keyboard.press("Enter")
    for i in range(n):
        assert page_label(page, i) == pytest.approx(expected.labels[i], abs=1e-9), f"frame {i + 1}"
    page.set_viewport_size({"width": 768, "height": 1024})
    screenshot(page, "label-tablet", full_page=True)
    page.set_viewport_size({"width": 1280, "height": 800})

    page.get_by_role("button", name="Submit all labels").click()
    page.wait_for_selector("#done:not([hidden])")
    # Every frame shown is counted (mixed-in known-answer frames are not told apart).
    done_text = page.inner_text("#done-text")
    assert f"Submitted your labels for all {n} frames of roll-out {rollout_id}" in done_text
    screenshot(page, "label-submitted")
    assert page.evaluate("Object.keys(localStorage).filter(k => k.includes('label-draft'))") == []

    # Through the API: every frame's label, as given, in the crowd tier, by this person.
    rows = dataset(server, run_id, "crowd", admin)
    real = [i for i, f in enumerate(frames) if f["frame_id"] in rows]
    assert len(rows) == limits.T == len(real)
    for i in real:
        row = rows[frames[i]["frame_id"]]
        assert (
            row["tier"] == "crowd" and row["labeller"] == crowd and row["rollout_id"] == rollout_id
        )
        assert row["control"] == pytest.approx(expected.control(i), abs=1e-9), f"frame {i + 1}"
    costs = server.api("GET", f"/runs/{run_id}/costs", admin).json()
    assert costs["by_tier"]["crowd"] == {"labels": limits.T, "demos": 1, "cost": pytest.approx(0.1)}
    assert costs["total"] == pytest.approx(0.1)


def test_a_turntable_correction_goes_into_the_labels_turntable_component(page, server, data):
    crowd, admin = data.person("crowd"), data.person("admin")
    run_id = data.run()
    data.rollout(run_id, 6, "crowd", seed=13)
    frames = open_label_page(page, server, crowd)
    n = len(frames)
    expected = Expected(frames)
    bound = float(limits.STEP_BOUNDS[3])
    slider = page.locator("#label-turn")
    assert float(slider.get_attribute("max")) == pytest.approx(math.degrees(bound))
    assert page.get_by_label("Table turn this step").count() == 1

    def ghost_mark_pixel(angle: float) -> list[int]:
        """The canvas pixel at the middle of the table mark turned to `angle` (rad)."""
        m = camera.geometry_description()["table_mark"]
        r = (m["inner"] + m["outer"]) / 2
        u, v = camera.world_to_pixel(np.array([r * math.cos(angle), r * math.sin(angle)]))
        k = page.evaluate("document.getElementById('overlay').width") / limits.IMAGE_SIZE
        return page.evaluate(
            "([x, y]) => Array.from(document.getElementById('overlay').getContext('2d')"
            ".getImageData(x, y, 1, 1).data)",
            [int((u + 0.5) * k), int((v + 0.5) * k)],
        )

    # The slider: 7.5 degrees counter-clockwise on frame 1; the ghost of the table's mark is
    # painted where that turn puts it, and moves away when the turn is undone.
    expected.start(0)
    s0 = state_of(frames[0])
    slider.fill("7.5")
    expected.labels[0][2] = clamp(3, s0[3], 7.5 * DEG)
    assert page_label(page, 0) == pytest.approx(expected.labels[0], abs=1e-9)
    assert page.locator("#label-turn-value").inner_text() == "+7.5°"
    turned = ghost_mark_pixel(s0[3] + 7.5 * DEG)
    slider.fill("-7.5")
    assert ghost_mark_pixel(s0[3] + 7.5 * DEG) != turned
    slider.fill("7.5")
    assert ghost_mark_pixel(s0[3] + 7.5 * DEG) == turned
    screenshot(page, "label-turntable")

    # The keyboard: the turn carries over to the next frame; E turns clockwise, Shift+Q five
    # steps counter-clockwise, stopping at the per-step bound.
    page.locator("#overlay").focus()
    plan = {1: [("e", 3)], 2: [("Shift+q", 3)], 3: [("0", 1)]}
    for i in range(n):
        expected.start(i)
        for key, times in plan.get(i, []):
            for _ in range(times):
                page.keyboard.press(key)
            if key == "0":  # the policy's own action again, on this frame and the next ones
                expected.accept(i)
            else:
                expected.key(i, key, times)
        assert page_label(page, i) == pytest.approx(expected.labels[i], abs=1e-9), f"frame {i + 1}"
        page.keyboard.press("Enter")
    assert expected.labels[1][2] == pytest.approx(4.5 * DEG)
    assert expected.labels[2][2] == pytest.approx(bound)
    page.get_by_role("button", name="Submit all labels").click()
    page.wait_for_selector("#done:not([hidden])")

    # Stored: the person's turn as the label's 4th component, the policy's own gripper.
    rows = dataset(server, run_id, "crowd", admin)
    real = [i for i, f in enumerate(frames) if f["frame_id"] in rows]
    assert len(real) == 6
    for i in real:
        control = rows[frames[i]["frame_id"]]["control"]
        assert control == pytest.approx(expected.control(i), abs=1e-9), f"frame {i + 1}"
        assert control[2] == frames[i]["policy_control"][2]
    # The loop compared each whole control, turn included. Which frames are the roll-out's own
    # and which are mixed-in known answers varies, so no frame index is assumed here.


def test_an_experts_labels_land_in_the_expert_tier_and_submit_charges_once(page, server, data):
    expert, admin = data.person("expert"), data.person("admin")
    run_id = data.run(current_tier="expert")
    data.rollout(run_id, 12, "expert", seed=5)
    frames = open_label_page(page, server, expert)
    assert "expert tier" in page.inner_text("main .lede")
    page.locator("#overlay").focus()
    for _ in range(len(frames)):
        page.keyboard.press("ArrowUp")
        page.keyboard.press("Enter")
    labels = page.evaluate("window.ladder.work.labels")
    assignment = page.evaluate("window.ladder.work.assignment.assignment_id")
    submit = page.get_by_role("button", name="Submit all labels")
    submit.click()
    page.wait_for_selector("#done:not([hidden])")
    rows = dataset(server, run_id, "expert", admin)
    assert {r["labeller"] for r in rows.values()} == {expert}
    by_frame = {f["frame_id"]: (lab, f) for lab, f in zip(labels, frames, strict=True)}
    for frame_id, row in rows.items():
        lab, f = by_frame[frame_id]
        assert row["control"] == pytest.approx(stored_control(lab, f), abs=1e-12)
    # The same body again (a retried submit) answers 200 and charges nothing more.
    token = page.locator('meta[name="csrf-token"]').get_attribute("content")
    body = {
        "labels": [
            {"frame_id": f["frame_id"], "control": stored_control(lab, f)}
            for lab, f in zip(labels, frames, strict=True)
        ]
    }
    again = page.request.post(
        server.url(f"/api/v1/assignments/{assignment}/labels"),
        data=body,
        headers={"X-CSRF-Token": token},
    )
    assert again.status == 200
    costs = server.api("GET", f"/runs/{run_id}/costs", admin).json()
    assert costs["by_tier"]["expert"]["labels"] == 12
    assert costs["by_tier"]["expert"]["cost"] == pytest.approx(12 * 1.0 / limits.T)
    assert costs["by_tier"]["crowd"]["labels"] == 0


def test_a_reload_in_the_middle_keeps_the_draft(page, server, data):
    crowd, admin = data.person("crowd"), data.person("admin")
    run_id = data.run()
    data.rollout(run_id, 10, "crowd", seed=8)
    frames = open_label_page(page, server, crowd)
    page.locator("#overlay").focus()
    for key in ["d", "d", "Enter", "w", "Enter", "Enter", "s", "s", "s"]:
        page.keyboard.press(key)
    before = page.evaluate("window.ladder.work")
    page.reload()
    page.wait_for_selector("#workspace:not([hidden])")
    assert "Resumed your draft" in page.inner_text("#status")
    after = page.evaluate("window.ladder.work")
    assert after["assignment"]["assignment_id"] == before["assignment"]["assignment_id"]
    assert after["labels"] == before["labels"] and after["done"] == before["done"]
    assert page.locator("#counter").inner_text().startswith(f"Frame 4 of {len(frames)}")
    assert page.locator("#progress-text").inner_text() == f"3 of {len(frames)}"
    screenshot(page, "label-resumed")
    # A closed tab too: a new page in the same browser profile resumes it.
    page.close()
    other = page.context.new_page()
    other.goto(server.url("/label"))
    other.wait_for_selector("#workspace:not([hidden])")
    assert other.evaluate("window.ladder.work.labels") == before["labels"]
    other.locator("#overlay").focus()
    for _ in range(len(frames) - 3):
        other.keyboard.press("Enter")
    other.get_by_role("button", name="Submit all labels").click()
    other.wait_for_selector("#done:not([hidden])")
    rows = dataset(server, run_id, "crowd", admin)
    first = frames[0]
    r, e, _, t = rows[first["frame_id"]]["control"]
    assert [r, e, t] == pytest.approx(before["labels"][0], abs=1e-12)


def test_an_expired_lease_is_said_plainly(page, server, data):
    from sqlalchemy import update

    from backend.db.base import utcnow
    from backend.db.models import Assignment

    crowd = data.person("crowd")
    run_id = data.run()
    data.rollout(run_id, 5, "crowd", seed=9)
    open_label_page(page, server, crowd)
    assignment = page.evaluate("window.ladder.work.assignment.assignment_id")
    with server.db.session() as s:
        s.execute(update(Assignment).where(Assignment.id == assignment).values(expires_at=utcnow()))
    page.wait_for_selector("#expired:not([hidden])", timeout=10_000)
    assert page.locator("#expired").is_visible() and not page.locator("#workspace").is_visible()
    assert "expired" in page.inner_text("#expired-text")
    assert "can no longer be submitted" in page.inner_text("#expired-text")
    screenshot(page, "label-expired")
    assert page.evaluate("Object.keys(localStorage).filter(k => k.includes('label-draft'))") == []


def test_with_no_work_the_page_says_so_and_checks_again_by_itself(page, server, data):
    crowd = data.person("crowd")
    run_id = data.run()
    sign_in(page, server, crowd, next_path="/label")
    page.wait_for_selector("#no-work:not([hidden])")
    assert "No roll-outs are waiting for labels" in page.inner_text("#no-work")
    assert page.locator("#no-work").is_visible() and not page.locator("#workspace").is_visible()
    screenshot(page, "label-no-work")
    data.rollout(run_id, 5, "crowd", seed=10)
    page.wait_for_selector("#workspace:not([hidden])", timeout=10_000)
    assert page.locator("#counter").inner_text().endswith("of 5") or "of" in page.inner_text(
        "#counter"
    )


def _set_sliders(page, correction: list[float]) -> None:
    """Set a frame's whole action with the three sliders (degrees, millimetres)."""
    r, e, t = correction
    page.locator("#label-rot").fill(f"{r / DEG:.1f}")
    page.locator("#label-ext").fill(f"{e * 1000:.1f}")
    page.locator("#label-turn").fill(f"{t / DEG:.1f}")


def test_known_answer_frames_mixed_into_real_work_give_the_quality_score(page, server, data):
    from sqlalchemy import select

    from backend.db import known_answers as ka
    from backend.db.models import Frame

    practice = set(data.known_answers())
    crowd, admin = data.person("crowd"), data.person("admin")
    run_id = data.run()
    # As the worker stores a roll-out for people: two of its own frames answered by the
    # simulated expert from their stored worlds.
    rollout_id = data.rollout(run_id, 8, "crowd", seed=11, quality=True)
    with server.db.session(write=False) as s:
        own = s.scalars(select(Frame.id).where(Frame.rollout_id == rollout_id).order_by(Frame.t))
        own = list(own)
        expert = dict(
            s.execute(
                select(ka.KnownAnswer.frame_id, ka.KnownAnswer.expert_control)
                .join(Frame, Frame.id == ka.KnownAnswer.frame_id)
                .where(Frame.rollout_id == rollout_id, ka.KnownAnswer.purpose == "quality")
            ).all()
        )
    assert len(expert) == ka.MIXED_PER_ASSIGNMENT
    frames = open_label_page(page, server, crowd)
    # Unannounced: the assignment is the roll-out's own 8 frames, in order, nothing added; the
    # quality frames are among them (never the first), shaped like the rest; no practice frame.
    ids = [f["frame_id"] for f in frames]
    assert ids == own and [f["t"] for f in frames] == list(range(8))
    quality = [i for i, f in enumerate(frames) if f["frame_id"] in expert]
    assert len(quality) == ka.MIXED_PER_ASSIGNMENT and 0 not in quality
    assert not practice & set(ids)
    assert {tuple(sorted(f)) for f in frames} == {tuple(sorted(frames[0]))}

    # The first quality frame is answered as the simulated expert would, the second far from it;
    # every other frame carries its starting value over.
    agree_at, miss_at = quality
    page.locator("#overlay").focus()
    for i, f in enumerate(frames):
        if i in quality:
            answer = expert[f["frame_id"]]
            if i == agree_at:
                _set_sliders(page, [answer[0], answer[1], answer[3]])
            else:
                _set_sliders(page, [-math.copysign(15 * DEG, answer[0] or 1.0), 0.0, 0.0])
            page.locator("#overlay").focus()
        page.keyboard.press("Enter")
    given = page.evaluate("window.ladder.work.labels")
    page.get_by_role("button", name="Submit all labels").click()
    page.wait_for_selector("#done:not([hidden])")
    assert f"all 8 frames of roll-out {rollout_id}" in page.inner_text("#done-text")

    # Every frame, the quality frames included, became a stored, paid label, as given.
    rows = dataset(server, run_id, "crowd", admin)
    assert sorted(rows) == sorted(own)
    for lab, f in zip(given, frames, strict=True):
        assert rows[f["frame_id"]]["control"] == pytest.approx(stored_control(lab, f), abs=1e-12)
    costs = server.api("GET", f"/runs/{run_id}/costs", admin).json()
    assert costs["by_tier"]["crowd"]["labels"] == 8
    assert costs["by_tier"]["crowd"]["cost"] == pytest.approx(8 * 0.1 / limits.T)
    # The two answers, judged against the expert's, are this person's quality score.
    verdicts = [
        ka.judge(stored_control(given[i], frames[i]), expert[frames[i]["frame_id"]]).agrees
        for i in quality
    ]
    assert verdicts == [True, False]
    overview = server.api("GET", "/admin/overview", admin).json()
    me = next(p for p in overview["people"] if p["username"] == crowd)
    assert (me["known_answers"], me["agreed"]) == (ka.MIXED_PER_ASSIGNMENT, 1)
    assert me["quality"] == pytest.approx(0.5)
    page.get_by_role("button", name="Sign out").click()
    sign_in(page, server, admin)
    person_row = page.locator("#people-body tr", has_text=crowd)
    person_row.wait_for()
    cells = person_row.locator("td").all_inner_texts()
    assert cells[5] == "1 of 2 agreed"
    assert cells[6] == "50%"
