"""The tutorial's virtual robots: one simulated episode per signed-in person, kept in memory.

A person's corrections move their robot through the real simulator (backend.sim.world.World),
so what they practise on behaves exactly like the roll-outs they will label. Robots live in this
process only (a tutorial is a few minutes of play, not data): at most MAX_ROBOTS, the least
recently used dropped first, and any idle for IDLE_SECONDS forgotten.
"""

from __future__ import annotations

import base64
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from backend.db.frames import encode_png
from backend.sim import limits
from backend.sim.render import render
from backend.sim.scenes import sample_scene
from backend.sim.seeds import MAX_SEED, check_seed
from backend.sim.world import World

MAX_ROBOTS = 256
IDLE_SECONDS = 3600.0
CLUTTER = (1, 3)  # a gentle first scene: a little clutter to steer around

OUTCOME_TEXT = {
    0: "the gripper does not touch the yellow disc yet",
    1: "the gripper touches the yellow disc but does not enclose it",
    2: "the yellow disc is enclosed between the fingers",
}


@dataclass
class Robot:
    world: World
    seed: int
    used: float


@dataclass(frozen=True)
class RobotView:
    """What the page shows after a reset or a step."""

    seed: int
    step: int
    max_steps: int
    state: np.ndarray
    outcome: int
    png: bytes

    @property
    def done(self) -> bool:
        return self.step >= self.max_steps

    @property
    def outcome_text(self) -> str:
        return OUTCOME_TEXT[self.outcome]

    @property
    def image_url(self) -> str:
        return "data:image/png;base64," + base64.b64encode(self.png).decode("ascii")


class VirtualRobots:
    """Thread-safe store of robots keyed by person id."""

    def __init__(self, max_robots: int = MAX_ROBOTS, idle_seconds: float = IDLE_SECONDS):
        self.max_robots = max_robots
        self.idle_seconds = idle_seconds
        self._robots: OrderedDict[int, Robot] = OrderedDict()
        self._lock = threading.Lock()

    def reset(self, person_id: int, seed: int | None = None) -> RobotView:
        """A fresh episode for this person (a random scene unless `seed` is given)."""
        if seed is None:
            seed = int(np.random.default_rng().integers(0, MAX_SEED, endpoint=True))
        seed = check_seed(seed)
        world = World(sample_scene(np.random.default_rng(seed), clutter=CLUTTER, shapes="train"))
        robot = Robot(world, seed, time.monotonic())
        with self._lock:
            self._forget_idle()
            self._robots[person_id] = robot
            self._robots.move_to_end(person_id)
            while len(self._robots) > self.max_robots:
                self._robots.popitem(last=False)
        return self._view(robot)

    def step(self, person_id: int, control: list[float]) -> RobotView:
        """Move this person's robot by one (already validated) physical control.

        KeyError if the person has no robot (never reset, or forgotten); ValueError once the
        episode's T steps are used up.
        """
        with self._lock:
            self._forget_idle()
            robot = self._robots[person_id]
            self._robots.move_to_end(person_id)
            robot.used = time.monotonic()
        # One person's robot is stepped by one request at a time in practice; the world itself
        # is not shared between people, so the lock need not cover the physics.
        if robot.world.t >= limits.T:
            raise ValueError(f"the episode is over after {limits.T} steps; start over")
        robot.world.step(np.asarray(control, dtype=np.float64))
        return self._view(robot)

    def _view(self, robot: Robot) -> RobotView:
        world = robot.world
        return RobotView(
            seed=robot.seed,
            step=world.t,
            max_steps=limits.T,
            state=world.state,
            outcome=int(world.outcome()),
            png=encode_png(render(world)),
        )

    def _forget_idle(self) -> None:
        cutoff = time.monotonic() - self.idle_seconds
        for key in [k for k, r in self._robots.items() if r.used < cutoff]:
            del self._robots[key]
