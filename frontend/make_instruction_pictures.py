"""Draw the pictures of the labelling page's instructions panel from the real renderer.

    .venv/bin/python frontend/make_instruction_pictures.py

Writes frontend/static/img/instructions-*.png (committed; the page loads nothing from elsewhere):
a real frame of a seeded scene at 2x with its parts named, and the same frame with a good and a
poor action drawn as the labelling page draws them (the arm now in blue, the corrected arm in
pink). The good action turns towards the goal as far as one step may and reaches; the poor
one turns the other way.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from backend.sim import camera, limits, robot
from backend.sim.render import render
from backend.sim.scenes import sample_scene
from backend.sim.world import World
from backend.supervisors.analytical import AnalyticalSupervisor
from backend.supervisors.base import Observation

OUT = Path(__file__).resolve().parent / "static" / "img"
SCALE = 2
BLUE = (255, 211, 127)  # BGR of the page's rgba(127, 211, 255): the arm now
PINK = (140, 62, 232)  # BGR of rgba(232, 62, 140): the corrected arm
WHITE = (255, 255, 255)


def big(image_rgb: np.ndarray) -> np.ndarray:
    bgr = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)
    return cv2.resize(bgr, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_NEAREST)


def px(xy) -> tuple[int, int]:
    u, v = camera.world_to_pixel(np.asarray(xy, dtype=float))
    return int(round((u + 0.5) * SCALE)), int(round((v + 0.5) * SCALE))


def outline(img: np.ndarray, state: np.ndarray, colour, width: int = 2) -> None:
    g = robot.arm_geometry(state)
    for poly in [g["shaft"], g["palm"], *g["fingers"]]:
        pts = np.array([px(p) for p in poly], np.int32)
        cv2.polylines(img, [pts], True, colour, width, cv2.LINE_AA)


def label(img: np.ndarray, text: str, at: tuple[int, int], colour=WHITE) -> None:
    x, y = at
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.55, 1)
    cv2.rectangle(img, (x - 3, y - h - 5), (x + w + 3, y + 5), (20, 20, 20), -1)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, colour, 1, cv2.LINE_AA)


def goal_pixel(image_rgb: np.ndarray) -> tuple[int, int]:
    r, g, b = (image_rgb[..., k].astype(int) for k in range(3))
    vs, us = np.nonzero((r > 170) & (g > 150) & (b < 110))
    return int(us.mean() * SCALE), int(vs.mean() * SCALE)


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    world = World(sample_scene(np.random.default_rng(7), clutter=(3, 4), shapes="train"))
    supervisor = AnalyticalSupervisor()
    for _ in range(12):  # a few steps in, the arm reaching into the table
        world.step(supervisor.control(Observation(world.state, render(world))))
    frame = render(world)
    state = np.asarray(world.state, dtype=float)
    # Good: turn towards the goal (as far as one step allows) and reach; poor: turn away.
    gu0, gv0 = goal_pixel(frame)
    goal = camera.pixel_to_world(np.array([gu0 / SCALE - 0.5, gv0 / SCALE - 0.5]))
    base = np.asarray(limits.ARM_BASE)
    towards = np.arctan2(-(goal[0] - base[0]), goal[1] - base[1]) - state[0]
    bound = limits.STEP_BOUNDS
    good = np.array([np.clip(towards, -bound[0], bound[0]), bound[1], 0.0, 0.0])
    poor = np.array([-np.sign(towards) * bound[0], bound[1], 0.0, 0.0])

    parts = big(frame)
    outline(parts, state, BLUE)
    gu, gv = goal_pixel(frame)
    label(parts, "goal (yellow)", (gu + 14, gv - 10))
    g = robot.arm_geometry(state)
    pu, pv = px(g["gripper_centre"])
    label(parts, "gripper: palm + 2 fingers", (pu + 16, pv + 24), BLUE)
    label(parts, "red: clutter (push as little as you can)", (10, 24))
    cv2.imwrite(str(OUT / "instructions-parts.png"), parts)

    for name, control in [("good", good), ("poor", poor)]:
        img = big(frame)
        moved = np.clip(state + control, limits.JOINT_LIMITS[:, 0], limits.JOINT_LIMITS[:, 1])
        outline(img, state, BLUE)
        outline(img, moved, PINK, 3)
        words = (
            "good: turn and reach towards the goal"
            if name == "good"
            else "poor: turns away from the goal, into clutter"
        )
        label(img, words, (10, 24), WHITE)
        cv2.imwrite(str(OUT / f"instructions-{name}.png"), img)
    print(f"wrote {OUT}/instructions-{{parts,good,poor}}.png")


if __name__ == "__main__":
    main()
