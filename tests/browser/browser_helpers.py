"""Helpers for the browser tests (imported by conftest.py and the tests; a unique module name
because tests/ folders are not packages)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from backend.sim import camera, limits

REPO = Path(__file__).resolve().parents[2]
SCREENSHOTS = REPO / "artifacts" / "screenshots"
PASSWORD = "correct-horse-battery"


def screenshot(page, name: str, *, full_page: bool = False) -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    page.screenshot(path=str(path), full_page=full_page)
    return path


def sign_in(page, server, username: str, password: str = PASSWORD, next_path: str = "") -> None:
    page.goto(server.url("/login" + (f"?next={next_path}" if next_path else "")))
    page.get_by_label("Username").fill(username)
    page.get_by_label("Password").fill(password)
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_url(lambda url: "/login" not in url)


def simulated_frames(n: int, seed: int, *, worlds: bool = False):
    """n frames of a real simulated episode driven by the analytical supervisor (a stand-in for a
    policy): images, states and the driving control as policy_control; with `worlds`, each frame's
    world snapshot too (as the worker stores them, so the simulated expert can answer frames)."""
    from backend.db.schemas import FrameIn
    from backend.sim.render import render
    from backend.sim.scenes import sample_scene
    from backend.sim.world import World
    from backend.supervisors.analytical import AnalyticalSupervisor
    from backend.supervisors.base import Observation

    world = World(sample_scene(np.random.default_rng(seed), clutter=(2, 4), shapes="train"))
    supervisor = AnalyticalSupervisor()
    frames = []
    for _ in range(n):
        image = render(world)
        control = supervisor.control(Observation(world.state, image))
        frames.append(
            FrameIn(
                image=image,
                state=world.state.tolist(),
                policy_control=control.tolist(),
                world_snapshot=world.snapshot() if worlds else None,
            )
        )
        world.step(control)
    return frames


def open_label_page(page, server, username: str) -> list[dict]:
    sign_in(page, server, username, next_path="/label")
    page.wait_for_selector("#workspace:not([hidden]), #status.error")
    assert page.locator("#workspace").is_visible(), page.inner_text("#status")
    return page.evaluate("window.ladder.work.assignment.frames")


def clamp(index: int, value: float, delta: float) -> float:
    """The page's rule, restated independently: the step bound narrowed by the joint limits."""
    b = float(limits.STEP_BOUNDS[index])
    lo, hi = limits.JOINT_LIMITS[index]
    low = min(0.0, max(-b, lo - value))
    high = max(0.0, min(b, hi - value))
    return min(high, max(low, delta))


def state_of(frame: dict) -> np.ndarray:
    return np.array([frame["state"][n] for n in limits.CONTROL_NAMES])


def rightward_sign(state: np.ndarray) -> int:
    """+1 if a larger rotation moves the palm right on screen (computed with the Python camera)."""
    a = camera.world_to_pixel(camera.arm_geometry(state)["palm_centre"])
    s2 = state.copy()
    s2[0] += 0.01
    b = camera.world_to_pixel(camera.arm_geometry(s2)["palm_centre"])
    return 1 if b[0] > a[0] else -1
