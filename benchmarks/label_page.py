"""How long labelling one 100-frame roll-out with the keyboard takes on the labelling page.

A scripted keyboard run in real Chromium against a real server, with human-like pauses from the
Keystroke-Level Model (Card, Moran & Newell): M = 1.35 s for a mental act (look and decide),
K = 0.28 s per key press (an average typist), R = 0.3 s to react to something seen (a simple
reaction time: the roll-out plays on meanwhile).

Two workflows:

- `exception` (the default; correction by exception): Space plays the roll-out; where the robot
  goes wrong the person stops (R, then Space), steps back to where it went wrong with `,`
  (one K for each frame played past during R), decides (M), sets the action (1-4 presses on one or
  two degrees of freedom), and plays on (Space); where the robot is right again, the same stop
  and `0` ("robot is right from here"). Which stretches of the roll-out are wrong is drawn from a
  seeded generator (--stops stretches of 4-15 frames). At the end: M and Enter on Submit.
- `per-frame` (the page as it was): per frame one M, the corrections (60% of frames none, the rest
  one to four arrow presses) and Enter.

It also runs the same keys without pauses: the page's own cost, on top of which the human time
sits (in the exception workflow that includes the playback itself, frames / fps seconds).

    .venv/bin/python benchmarks/label_page.py [--workflow exception|per-frame] [--frames 100]
        [--stops 5] [--fps 10] [--mental 1.35] [--keystroke 0.28] [--reaction 0.3]
        [--no-human]   # only the machine-speed run

Prints the times, the key presses and drags per roll-out, and checks through the API that the
labels stored are the ones meant (exception workflow: the robot's own action outside the wrong
stretches, the person's inside).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from backend.health import free_port, start_server

PASSWORD = "benchmark-password"


def set_up(data_dir: Path, n_frames: int, rollouts: int) -> None:
    from backend.db.frames import FrameStore
    from backend.db.migrate import upgrade
    from backend.db.people import create_person
    from backend.db.rollouts import analytical_frames, create_rollout, queue_for_labelling
    from backend.db.runs import create_run, update_run_state
    from backend.db.schemas import RunCreate
    from backend.db.session import Database
    from backend.settings import Settings

    settings = Settings()
    upgrade(settings.sqlalchemy_url)
    db = Database(settings.sqlalchemy_url)
    store = FrameStore(settings.frames_dir)
    with db.session() as s:
        create_person(s, "worker", PASSWORD, "crowd", settings)
        create_person(s, "admin", PASSWORD, "admin", settings)
        run = create_run(s, RunCreate(name="benchmark", tiers=[{"tier": "crowd", "demos": 10}]))
        update_run_state(s, run.id, status="waiting_for_labels", current_tier="crowd", round=1)
        for k in range(rollouts):
            rollout = create_rollout(
                s,
                run.id,
                1,
                None,
                analytical_frames(n_frames, k, clutter=(3, 6)),
                store,
                tier="crowd",
            )
            queue_for_labelling(s, rollout.id, "crowd")
    db.dispose()


def sign_in(page, base: str) -> None:
    page.goto(base + "/login")
    page.get_by_label("Username").fill("worker")
    page.get_by_label("Password").fill(PASSWORD)
    page.get_by_role("button", name="Sign in").click()
    page.wait_for_url(lambda url: "/login" not in url)


def open_rollout(page, base: str) -> list[dict]:
    page.goto(base + "/label")
    page.wait_for_selector("#workspace:not([hidden])")
    page.locator("#overlay").focus()
    return page.evaluate("window.ladder.work.assignment.frames")


class Keys:
    """Key presses through Playwright, counted, each followed by a K pause."""

    def __init__(self, page, pause):
        self.page, self.pause, self.count = page, pause, 0

    def press(self, key: str, times: int = 1) -> None:
        for _ in range(times):
            self.page.keyboard.press(key)
            self.count += 1
            self.pause("K")


def per_frame_rollout(page, base: str, keys_per_frame: list[list[str]], pause) -> tuple[float, int]:
    """The page as it was: every frame looked at, corrected where needed, Enter."""
    n = len(open_rollout(page, base))
    keys = Keys(page, pause)
    started = time.perf_counter()
    for i in range(n):
        pause("M")
        for key in keys_per_frame[i % len(keys_per_frame)]:
            keys.press(key)
        keys.press("Enter")
    pause("M")
    keys.press("Enter")  # focus is on the submit button after the last frame
    page.wait_for_selector("#done:not([hidden])")
    return time.perf_counter() - started, keys.count


def wrong_stretches(n: int, stops: int, rng: np.random.Generator) -> list[tuple[int, int, list]]:
    """(first frame, first frame where the robot is right again, [(degree of freedom, presses)])
    per stretch where the robot goes wrong."""
    out = []
    if stops < 1:
        return out
    slot = n // stops
    for k in range(stops):
        length = int(rng.integers(4, max(5, min(16, slot - 1))))  # within its slot
        first = k * slot + int(rng.integers(1, max(2, slot - length)))
        end = first + length
        if end > n - 6:  # too near the end to stop for: it runs to the end
            end = n
        dofs = rng.choice(["rotation", "extension"], int(rng.integers(1, 3)), replace=False)
        out.append((first, end, [(str(d), int(rng.integers(1, 5))) for d in dofs]))
    return out


def correction_keys(frame: dict, moves: list[tuple[str, int]]) -> list[str]:
    """The keys that move a frame's action away from the robot's own: each degree of freedom
    towards the other side of zero from the policy's (so there is room within the bounds), the
    rotation keys by which way they move the arm on screen (as the page maps them)."""
    from backend.sim import camera, robot

    state = np.array([frame["state"][k] for k in ("rotation", "extension", "gripper", "turntable")])
    pc = frame["policy_control"]
    a = camera.world_to_pixel(robot.arm_geometry(state)["palm_centre"])[0]
    b = camera.world_to_pixel(robot.arm_geometry(state + [0.01, 0, 0, 0])["palm_centre"])[0]
    rightward = 1 if b > a else -1
    keys = []
    for dof, presses in moves:
        if dof == "extension":
            key = "ArrowDown" if pc[1] > 0 else "ArrowUp"
        else:
            more = pc[0] <= 0  # a larger rotation is wanted
            key = "ArrowRight" if (rightward > 0) == more else "ArrowLeft"
        keys += [key] * presses
    return keys


def exception_rollout(page, base: str, stretches, pause) -> tuple:
    """Correction by exception: play, stop where it goes wrong, set, play on; "robot is right"
    where it is right again. Returns (seconds, key presses, the page's labels, the frames)."""
    frames = open_rollout(page, base)
    n = len(frames)
    keys = Keys(page, pause)
    index = lambda: page.evaluate("window.ladder.work.index")  # noqa: E731

    def stop_at(frame: int) -> None:
        """Play until `frame` is on screen, react, stop, step back to it."""
        while index() < frame:
            time.sleep(0.005)
        pause("R")
        keys.press(" ")
        keys.press(",", max(0, index() - frame))
        pause("M")

    started = time.perf_counter()
    pause("M")
    keys.press(" ")  # play
    for first, end, moves in stretches:
        stop_at(first)
        for key in correction_keys(frames[first], moves):
            keys.press(key)
        if end >= n:
            keys.press(" ")
            break
        keys.press(" ")
        stop_at(end)
        keys.press("0")
        keys.press(" ")
    # The roll-out plays to its end (polled: the page's CSP refuses wait_for_function's eval);
    # Enter goes to Submit, Enter submits.
    while page.evaluate("window.ladder.playing || window.ladder.work.done.includes(false)"):
        time.sleep(0.02)
    labels = page.evaluate("window.ladder.work.labels")
    rollout_id = page.evaluate("window.ladder.work.assignment.rollout_id")
    pause("M")
    keys.press("Enter", 2)
    page.wait_for_selector("#done:not([hidden])")
    return time.perf_counter() - started, keys.count, labels, frames, rollout_id


def stored_controls(base: str, rollout_id: int) -> dict[int, list[float]]:
    token = httpx.post(
        base + "/api/v1/auth/token", data={"username": "admin", "password": PASSWORD}
    ).json()["access_token"]
    r = httpx.get(
        base + "/api/v1/runs/1/dataset",
        params={"tier": "crowd", "format": "jsonl"},
        headers={"Authorization": f"Bearer {token}"},
        timeout=60,
    )
    r.raise_for_status()
    rows = [json.loads(line) for line in r.text.splitlines() if line.strip()]
    return {row["frame_id"]: row["control"] for row in rows if row["rollout_id"] == rollout_id}


def check_exception_labels(base: str, rollout_id: int, frames, labels, stretches) -> str:
    """The stored labels are the page's, and are the robot's own action exactly outside the wrong
    stretches and not inside them."""
    n = len(frames)
    wrong = np.zeros(n, bool)
    for first, end, _ in stretches:
        wrong[first:end] = True
    stored = stored_controls(base, rollout_id)
    bad = []
    for i, f in enumerate(frames):
        control = stored[f["frame_id"]]
        r, e, t = labels[i]
        pc = f["policy_control"]
        if not np.allclose(control, [r, e, pc[2], t], atol=1e-12):
            bad.append(f"frame {i + 1}: stored {control} is not the page's {labels[i]}")
        own = np.allclose(control, pc, atol=1e-12)
        if own == wrong[i]:
            bad.append(
                f"frame {i + 1}: {'the robot' if own else 'a correction'} in a "
                f"{'wrong' if wrong[i] else 'right'} stretch"
            )
    if bad:
        raise SystemExit("labels not as meant:\n" + "\n".join(bad[:10]))
    return f"{int(wrong.sum())} frames corrected, {n - int(wrong.sum())} the robot's own, as meant"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workflow", choices=["exception", "per-frame"], default="exception")
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--stops", type=int, default=5, help="wrong stretches in the roll-out")
    parser.add_argument("--fps", type=int, default=10, help="playback speed (the page's default)")
    parser.add_argument("--mental", type=float, default=1.35, help="seconds per look-and-decide")
    parser.add_argument("--keystroke", type=float, default=0.28, help="seconds per key press")
    parser.add_argument("--reaction", type=float, default=0.3, help="seconds to react to a sight")
    parser.add_argument("--no-human", action="store_true", help="skip the run with pauses")
    args = parser.parse_args()
    if args.frames < 1 or min(args.mental, args.keystroke, args.reaction) < 0 or args.stops < 0:
        raise SystemExit("error: --frames must be >= 1, --stops and the pauses non-negative")
    if args.workflow == "exception" and args.fps not in (4, 6, 8, 10, 12, 15, 20):
        raise SystemExit("error: --fps must be one of the page's speeds: 4 6 8 10 12 15 20")

    rng = np.random.default_rng(0)
    keys = []
    for _ in range(args.frames):
        if rng.random() < 0.6:
            keys.append([])
        else:
            key = str(rng.choice(["ArrowLeft", "ArrowRight", "ArrowUp", "ArrowDown"]))
            keys.append([key] * int(rng.integers(1, 5)))
    stretches = wrong_stretches(args.frames, args.stops, np.random.default_rng(1))

    tmp = Path(tempfile.mkdtemp(prefix="ladder-label-bench-"))
    env = {
        **os.environ,
        "LADDER_DATA_DIR": str(tmp),
        "LADDER_ARGON2_TIME_COST": "1",
        "LADDER_ARGON2_MEMORY_KIB": "256",
        "LADDER_ARGON2_PARALLELISM": "1",
    }
    env.pop("DATABASE_URL", None)
    os.environ.update(env)
    set_up(tmp, args.frames, rollouts=2)
    port = free_port()
    server = start_server(env, port, stdout=sys.stderr)  # its log with this one's
    base = f"http://127.0.0.1:{port}"
    try:
        from playwright.sync_api import sync_playwright

        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path="/usr/bin/chromium",
                headless=True,
                args=[
                    "--no-sandbox",
                    "--disable-gpu",
                    "--disable-background-networking",
                    "--disable-component-update",
                ],
            )
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            sign_in(page, base)
            durations = {"M": args.mental, "K": args.keystroke, "R": args.reaction}
            sleep = lambda kind: time.sleep(durations[kind])  # noqa: E731
            if args.workflow == "per-frame":
                machine, presses = per_frame_rollout(page, base, keys, lambda kind: None)
            else:
                # The page's playback speed, as the person would set it (+/-), then a roll-out.
                page.goto(base + "/label")
                page.wait_for_selector("#workspace:not([hidden])")
                speed = lambda: int(page.inner_text("#speed").split()[0])  # noqa: E731
                while speed() != args.fps:
                    page.click("#faster" if speed() < args.fps else "#slower")
                machine, presses, *_ = exception_rollout(page, base, stretches, lambda kind: None)
            playback = f", of which playback {args.frames / args.fps:.0f} s"
            print(
                f"{args.workflow} workflow, machine speed: {args.frames} frames, {presses} key "
                f"presses, 0 drags in {machine:.1f} s "
                f"({1000 * machine / args.frames:.0f} ms per frame of page time"
                + (playback if args.workflow == "exception" else "")
                + ")"
            )
            if not args.no_human:
                if args.workflow == "per-frame":
                    human, presses = per_frame_rollout(page, base, keys, sleep)
                    model = args.frames * args.mental + args.mental + presses * args.keystroke
                    check = ""
                else:
                    human, presses, labels, frames, rollout_id = exception_rollout(
                        page, base, stretches, sleep
                    )
                    stops = 2 * len(stretches)
                    model = (args.mental * (1 + stops + 1) + presses * args.keystroke
                             + stops * args.reaction)  # fmt: skip
                    check = "; " + check_exception_labels(
                        base, rollout_id, frames, labels, stretches
                    )
                print(
                    f"with human-like pauses (KLM M={args.mental} s, K={args.keystroke} s, "
                    f"R={args.reaction} s): {human:.1f} s = {human / 60:.2f} min for one "
                    f"{args.frames}-frame roll-out ({human / args.frames:.2f} s per frame; "
                    f"{presses} key presses, 0 drags; pauses alone {model:.1f} s){check}"
                )
            browser.close()
        token = httpx.post(
            base + "/api/v1/auth/token", data={"username": "admin", "password": PASSWORD}
        ).json()["access_token"]
        costs = httpx.get(
            base + "/api/v1/runs/1/costs", headers={"Authorization": f"Bearer {token}"}
        ).json()
        print(
            f"through the API: {costs['by_tier']['crowd']['labels']} crowd labels, "
            f"cost {costs['total']:.3f}"
        )
    finally:
        server.terminate()
        server.wait(10)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
