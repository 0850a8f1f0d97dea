"""Helpers for the browser tests (imported by conftest.py and the tests; a unique module name
because tests/ folders are not packages)."""

from __future__ import annotations

import itertools
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
from sqlalchemy import update

from backend.db.rollouts import analytical_frames as simulated_frames
from backend.health import free_port, server_env, start_server
from backend.sim import camera, limits, robot

REPO = Path(__file__).resolve().parents[2]
SCREENSHOTS = REPO / "artifacts" / "screenshots"
PASSWORD = "correct-horse-battery"


PHONE = {"width": 375, "height": 800}  # a phone's window, for the pages' narrow layouts


def no_sideways_scroll(page, width: int = PHONE["width"]) -> None:
    """Nothing wider than the window: no sideways scrolling of the page (wide tables scroll
    inside their own box); the assertion names the first elements that stick out."""
    wide = page.evaluate(
        """w => [...document.querySelectorAll('body *')]
            .filter(e => e.getBoundingClientRect().right > w + 0.5)
            .filter(e => !(e.parentElement && e.parentElement.closest('.table-wrap')))
            .slice(0, 5).map(e => e.tagName + '#' + e.id + '.' + e.className)""",
        width,
    )
    assert page.evaluate("document.documentElement.scrollWidth") <= width, wide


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


# Short page timings so polling, lease renewal and dashboard refresh happen within a test.
PAGE_TIMINGS = {
    "LADDER_PAGE_POLL_MS": "700",
    "LADDER_PAGE_RENEW_MS": "1500",
    "LADDER_PAGE_REFRESH_MS": "700",
}


@dataclass
class Server:
    """A running server, and its database and frame store opened in this process."""

    base_url: str
    settings: object
    db: object
    store: object

    def url(self, path: str) -> str:
        return self.base_url + path

    def token(self, username: str, password: str = PASSWORD) -> str:
        r = httpx.post(
            self.url("/api/v1/auth/token"),
            data={"username": username, "password": password},
            timeout=30,  # as api(): a busy machine's first sign-in can take longer than 5 s
        )
        r.raise_for_status()
        return r.json()["access_token"]

    def api(self, method: str, path: str, username: str, **kwargs) -> httpx.Response:
        headers = {"Authorization": f"Bearer {self.token(username)}"}
        return httpx.request(
            method, self.url("/api/v1" + path), headers=headers, timeout=30, **kwargs
        )


@contextmanager
def running_server(
    data_dir: Path, secret_key: str, *, timeout: float = 60.0, **env_extra: str
) -> Iterator[Server]:
    """`ladder serve` on a free port with `data_dir` as LADDER_DATA_DIR and its SQLite
    database migrated to head: cheap password hashing (the tests sign in many times), the short
    PAGE_TIMINGS, more environment in `env_extra`. Its log is data_dir/server.log."""
    from backend.db.frames import FrameStore
    from backend.db.migrate import upgrade
    from backend.db.session import Database
    from backend.settings import Settings

    # The server's settings, built here without touching this process's environment (other tests
    # in the session read it).
    settings = Settings(
        data_dir=data_dir,
        database_url=f"sqlite:///{data_dir / 'ladder.db'}",
        secret_key=secret_key,
        argon2_time_cost=1,
        argon2_memory_kib=256,
        argon2_parallelism=1,
    )
    upgrade(settings.sqlalchemy_url)
    port = free_port()
    log = open(data_dir / "server.log", "wb")  # noqa: SIM115  (closed below)
    try:
        proc = start_server(
            server_env(settings, **PAGE_TIMINGS, **env_extra), port, stdout=log, timeout=timeout
        )
    except RuntimeError as exc:
        log.close()
        raise RuntimeError(f"{exc}:\n{(data_dir / 'server.log').read_text()}") from None
    db = Database(settings.sqlalchemy_url)
    try:
        yield Server(f"http://127.0.0.1:{port}", settings, db, FrameStore(settings.frames_dir))
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
        db.dispose()


_names = itertools.count(1)


class Data:
    """Test data through the service layer, each test with its own names and its own run."""

    def __init__(self, server: Server):
        self.server = server

    def person(self, role: str, prefix: str | None = None) -> str:
        from backend.db.people import create_person

        name = f"{prefix or role}{next(_names)}"
        with self.server.db.session() as s:
            create_person(s, name, PASSWORD, role, self.server.settings)
        return name

    def person_named(self, username: str, role: str) -> str:
        """A person whose name the API would refuse (to prove the pages escape what they show)."""
        from backend.db.models import Person
        from backend.db.people import hash_password

        with self.server.db.session() as s:
            s.add(
                Person(
                    username=username,
                    role=role,
                    password_hash=hash_password(PASSWORD, self.server.settings),
                )
            )
        return username

    def run(
        self,
        tiers=(("analytical", 10), ("crowd", 5), ("expert", 5)),
        name: str | None = None,
        current_tier: str = "crowd",
    ) -> int:
        """A new running run; every earlier run is marked done so only this one hands out work."""
        from backend.db.models import Run
        from backend.db.runs import create_run, update_run_state
        from backend.db.schemas import RunCreate

        with self.server.db.session() as s:
            s.execute(update(Run).where(Run.status != "done").values(status="done"))
            run = create_run(
                s,
                RunCreate(
                    name=name or f"run {next(_names)}",
                    tiers=[{"tier": t, "demos": d} for t, d in tiers],
                ),
            )
            update_run_state(
                s, run.id, status="waiting_for_labels", current_tier=current_tier, round=1
            )
            return run.id

    def known_answers(self, count: int = 4) -> list[int]:
        """The known-answer frames' ids, built (by the simulated expert) if there are none."""
        from backend.db import known_answers as ka

        with self.server.db.session(write=False) as s:
            existing = [a.frame_id for a in ka.list_known_answers(s)]
        if existing:
            return existing
        generated = ka.generate_frames(count)
        with self.server.db.session() as s:
            return [a.frame_id for a in ka.add_known_answers(s, self.server.store, generated)]

    def rollout(
        self, run_id: int, n_frames: int, tier: str, seed: int = 0, *, quality: bool = False
    ) -> int:
        """A queued roll-out; with `quality`, as the worker stores one for people: its frames'
        worlds kept and a few of its own frames answered by the simulated expert."""
        from backend.db import known_answers as ka
        from backend.db.rollouts import create_rollout, queue_for_labelling

        frames = simulated_frames(n_frames, seed, worlds=quality)
        # The planner runs outside the transaction, as in the worker.
        answers = (
            ka.answer_rollout_frames([f.world_snapshot for f in frames], seed) if quality else []
        )
        with self.server.db.session() as s:
            rollout = create_rollout(
                s, run_id, 1, None, frames, self.server.store, tier=tier, seed=seed
            )
            queue_for_labelling(s, rollout.id, tier)
            if quality:
                ka.add_rollout_known_answers(s, rollout.id, answers, seed)
            return rollout.id


def open_label_page(page, server, username: str) -> list[dict]:
    sign_in(page, server, username, next_path="/label")
    page.wait_for_selector("#workspace:not([hidden]), #status.error")
    assert page.locator("#workspace").is_visible(), page.inner_text("#status")
    return page.evaluate("window.ladder.work.assignment.frames")


def client_of_world(page, xy) -> np.ndarray:
    """World metres -> client (CSS) pixels, by the page's own overlay."""
    return np.array(
        page.evaluate("xy => window.ladder.overlay.clientPoint(xy)", list(map(float, xy)))
    )


def ghost_palm(page, overlay: str = "window.ladder.overlay") -> list[float]:
    """Where the ghost arm's palm is on `overlay` (the labelling page's, or the tutorial's
    virtual robot's), in client pixels."""
    return page.evaluate(
        f"(() => {{ const o = {overlay};"
        " return o.clientPoint(o.geom.arm(o.ghostState()).palmCentre); })()"
    )


def drag(page, start, end, steps: int = 12, shift: bool = False) -> None:
    """A mouse drag from `start` to `end` (client pixels) in `steps` moves, Shift held if asked."""
    if shift:
        page.keyboard.down("Shift")
    page.mouse.move(*start)
    page.mouse.down()
    for k in range(1, steps + 1):
        t = k / steps
        page.mouse.move(start[0] + (end[0] - start[0]) * t, start[1] + (end[1] - start[1]) * t)
    page.mouse.up()
    if shift:
        page.keyboard.up("Shift")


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
    a = camera.world_to_pixel(robot.arm_geometry(state)["palm_centre"])
    s2 = state.copy()
    s2[0] += 0.01
    b = camera.world_to_pixel(robot.arm_geometry(s2)["palm_centre"])
    return 1 if b[0] > a[0] else -1
