"""The simulated expert: a physics look-ahead planner on copies of the world (tier "sim_expert").

A stand-in for the expert in offline experiments, named as simulated everywhere its results
appear. Where the simulated crowd judges by eye which way round is clear, the expert *tries*:
every label is a round of the cross-entropy method over approach manoeuvres, each scored by
simulating it forward on a private copy of the pymunk world, with a receding horizon.

- The decision variables are the parameters of an approach (sim_crowd.Approach: the table angle
  to turn to before reaching in, a sideways aim offset, the grasp depth); a candidate's controls
  over the horizon come from the same bounded feedback law the crowd uses
  (sim_crowd.approach_control), so every simulated control lies within STEP_BOUNDS.
- Like the crowd, it corrects what the labelling page lets a person correct (`corrects` =
  agreement.HUMAN_COMPONENTS: rotation, extension, turntable). It never commands the gripper:
  every candidate holds the current opening (the plan's opening is pinned to it), so the
  look-ahead simulates what is executed; on a policy's roll-out the gripper component of its
  label is the policy's own control (base.as_label, applied by backend.learning.rollouts).
- Each label: the incumbent plan (warm start: the previous frame's best, carried over when
  frames arrive in order), the crowd's by-eye choice and (`carry_on`) reaching in at the table's
  present angle are rolled out on copies for `horizon` steps (or to the episode's end, whichever
  is sooner). If one of them already predicts a clean grasp it is kept; otherwise fresh samples
  (around the incumbent, plus a few table angles drawn all the way round for exploration) are
  rolled out too, the best `elites` refit the sampling distribution, and so on for `iterations`
  CEM iterations. The best plan's first control is the label. So the look-ahead spends its
  compute where the outcome is in doubt. With `hold_turn` the table angle of the episode's
  first plan is kept: later labels search only the reach (aim offset, depth) at it.
- Rollouts are scored by a shaped objective at their last state: the outcome (0/1/2; 2 only
  with no clutter caught between the fingers), a penalty for clutter between the fingers, the
  goal's distance from the gripper's centre, and a bonus for enclosing the goal early (robust to
  what happens after); a small tie-breaker prefers plans close to the conventional (by-eye)
  one. A rollout stops early once it holds a clean grasp (outcome 2) at the plan's depth, since
  the feedback law then holds still.

Copies: the world is serialised once per label (the same deep copy as World.copy(), done by
pickle) and each candidate restores a fresh copy from those bytes, about 3x cheaper than a
deep copy per candidate. The world given in obs.world is never stepped or changed.

Deterministic for a given seed: each label's samples come from a generator seeded by
(seed, scene, step), and the warm start only depends on the frames labelled before in order.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from backend.sim import limits, robot
from backend.sim.outcome import Outcome, is_enclosed
from backend.supervisors.agreement import HUMAN_COMPONENTS
from backend.supervisors.base import Observation, check_cost_per_demo, checked_seed
from backend.supervisors.sim_crowd import (
    DEFAULT_DEPTH,
    Approach,
    approach_control,
    clearest_approach,
    clutter_between_fingers,
    require_world,
    scene_key,
)
from backend.supervisors.tiers import COST_PER_DEMO

if TYPE_CHECKING:
    from backend.sim.world import World

_JL = limits.JOINT_LIMITS
_OFFSET_RANGE = 0.05  # metres either side
_DEPTH_RANGE = (0.024, 0.045)  # goal centre ahead of the palm face, metres
# Deviation from the conventional plan costs TIE_BREAK per unit of these scales (a tie-breaker:
# far below the objective's steps of 3 per outcome level).
_PLAN_SCALE = np.array([math.pi, _OFFSET_RANGE, 0.05, 0.01])
TIE_BREAK: float = 0.05


@dataclass(frozen=True)
class Rollout:
    """One simulated candidate: its plan, its score, and what it predicted."""

    plan: Approach
    score: float
    outcome: int
    clean: bool  # outcome 2: the goal enclosed with no clutter between the fingers


def rollout_score(
    world: World, first_enclosed: int | None, horizon: int
) -> tuple[float, int, bool]:
    """The shaped objective of a rollout's last state (higher is better): score, outcome, clean.

    outcome in {0, 1, 2} weighs most (backend.sim.outcome: 2 needs the goal between the fingers
    with no clutter caught there); the metres of clutter outline between the fingers and the
    goal's distance from the gripper's centre guide plans that are not there yet; enclosing the
    goal early earns up to 1 more. `clean` is outcome == 2.
    """
    state = world.state
    outcome = world.outcome()
    clean = outcome == Outcome.ENCLOSED
    clutter = 0.0 if clean else clutter_between_fingers(world, state)
    centre = robot.arm_geometry(state)["gripper_centre"]
    distance = float(np.linalg.norm(world.goal_position() - centre))
    score = 3.0 * outcome - 20.0 * clutter - 5.0 * distance
    if first_enclosed is not None:
        score += 1.0 - first_enclosed / max(horizon, 1)
    return score, outcome, clean


@dataclass
class SimExpertSupervisor:
    """Cross-entropy-method look-ahead over approach plans; implements base.Supervisor.

    seed: seeds the planner's sampling (labels are deterministic for a given seed).
    samples: candidate rollouts per CEM iteration; iterations: CEM iterations per label;
      elites: how many best candidates refit the sampling distribution.
    horizon: look-ahead in control steps (capped by the steps left in the episode).
    A label simulates two rollouts (warm start, by-eye plan; with carry_on three) when one of
    them predicts a clean grasp, else up to samples * iterations, each up to `horizon` steps:
    about 2 ms per copy plus 0.1-0.3 ms per simulated step on one core.
    """

    seed: int = 0
    tier: str = "sim_expert"
    corrects: ClassVar[tuple[int, ...]] = HUMAN_COMPONENTS
    cost_per_demo: float = COST_PER_DEMO["sim_expert"]
    samples: int = 6
    iterations: int = 2
    elites: int = 2
    horizon: int = 45
    episode_length: int = limits.T
    # Also try carrying on at the table's present angle (reaching in from where it stands):
    # on a policy's roll-out the look-ahead otherwise weighs only its own plan and the by-eye
    # one, and asks to pull back and turn even where reaching on would make a clean grasp.
    carry_on: bool = False
    # Keep to the table angle of the scene's first plan: later labels of the scene re-plan only
    # the reach (aim offset, depth) at that angle, as a person holds to the way round they chose.
    # On a policy's roll-out the look-ahead otherwise re-plans the turn from every state the
    # policy's mistakes lead to, and its target angle flips between directions frame to frame.
    hold_turn: bool = False
    _held_turn: float | None = field(default=None, init=False, repr=False)
    _incumbent: Approach | None = field(default=None, init=False, repr=False)
    _last_t: int | None = field(default=None, init=False, repr=False)
    _scene: int | None = field(default=None, init=False, repr=False)
    last_rollouts: list[Rollout] = field(default_factory=list, init=False, repr=False)

    def __post_init__(self) -> None:
        checked_seed(self.seed)
        for name in ("samples", "iterations", "elites", "horizon", "episode_length"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.elites > self.samples:
            raise ValueError(f"elites ({self.elites}) cannot exceed samples ({self.samples})")
        check_cost_per_demo(self.cost_per_demo)

    def reset(self, seed: int | None = None) -> None:
        """Forget the warm start (the next label plans from scratch); optionally reseed."""
        if seed is not None:
            self.seed = checked_seed(seed)
        self._incumbent = self._last_t = self._scene = self._held_turn = None

    # --- planning -----------------------------------------------------------------------------

    def _bounds(self, world: World, turn: float | None) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of the plan vector [turntable, aim_offset, opening, depth].

        The opening is pinned to the current one: the gripper is not the expert's to command;
        so is the table angle to `turn` where one is held.
        """
        opening = float(world.state[2])
        lo = np.array([_JL[3, 0], -_OFFSET_RANGE, opening, _DEPTH_RANGE[0]])
        hi = np.array([_JL[3, 1], _OFFSET_RANGE, opening, _DEPTH_RANGE[1]])
        if turn is not None:
            lo[0] = hi[0] = turn
        return lo, hi

    @staticmethod
    def _vector(plan: Approach) -> np.ndarray:
        return np.array([plan.turntable, plan.aim_offset, plan.opening, plan.depth])

    @staticmethod
    def _plan(vector: np.ndarray) -> Approach:
        return Approach(*(float(v) for v in vector))

    def _simulate(
        self, blob: bytes, plan: Approach, steps: int, conventional: np.ndarray
    ) -> Rollout:
        model: World = pickle.loads(blob)
        first_enclosed = None
        for k in range(steps):
            model.step(approach_control(model, model.state, plan))
            if is_enclosed(model.goal_position(), model.goal_radius, model.state):
                first_enclosed = k if first_enclosed is None else first_enclosed
                # The feedback law holds still once a clean grasp is made (the goal at the plan's
                # depth), so it stays as it is: no need to simulate the rest of the horizon.
                if model.outcome() == Outcome.ENCLOSED and not np.any(
                    approach_control(model, model.state, plan)
                ):
                    break
        score, outcome, clean = rollout_score(model, first_enclosed, steps)
        # Tie-break toward the conventional approach (the crowd's by-eye choice): among plans
        # the physics rates alike the expert does what a person would, so the tiers agree
        # wherever the look-ahead has no reason to differ.
        score -= TIE_BREAK * float(np.sum(np.abs(self._vector(plan) - conventional) / _PLAN_SCALE))
        return Rollout(plan=plan, score=score, outcome=outcome, clean=clean)

    def plan(self, world: World) -> Approach:
        """The best approach found from this world's state (updates the warm start)."""
        t = int(world.t)
        key = scene_key(world)
        same_scene = self._scene == key
        warm = self._incumbent is not None and same_scene and self._last_t == t - 1
        held = self._held_turn if self.hold_turn and same_scene else None
        rng = np.random.default_rng([int(self.seed), key, t])
        steps = max(min(self.horizon, self.episode_length - t), 1)
        blob = pickle.dumps(world, protocol=pickle.HIGHEST_PROTOCOL)
        lo, hi = self._bounds(world, held)

        by_eye, _ = clearest_approach(world, depth=DEFAULT_DEPTH, opening=float(lo[2]))
        conventional = self._vector(by_eye)
        seeds = [by_eye]
        present = float(world.state[3])
        if self.carry_on and held is None and abs(present - by_eye.turntable) > 1e-9:
            seeds.append(dataclasses.replace(by_eye, turntable=present))
        if warm:
            assert self._incumbent is not None
            # at today's opening: on a policy's roll-out the policy may have moved the gripper
            seeds.insert(0, dataclasses.replace(self._incumbent, opening=float(lo[2])))
        if held is not None:  # every plan at the held angle (the by-eye one too, then)
            seeds = [dataclasses.replace(plan, turntable=held) for plan in seeds]
            if warm and seeds[0] == seeds[-1]:
                seeds.pop()
        mean = self._vector(seeds[0])
        # no search over the opening, nor over the table angle while one is held
        std = np.array([0.0 if held is not None else math.radians(40.0), 0.02, 0.0, 0.006])

        evaluated: list[Rollout] = []
        # The warm start, the by-eye plan and carrying on first: while one of them predicts a
        # clean grasp, the best of them is kept without sampling more (so most labels of an
        # episode that is going well cost two or three rollouts).
        evaluated.extend(self._simulate(blob, plan, steps, conventional) for plan in seeds)
        for iteration in range(self.iterations):
            if any(r.clean for r in evaluated):
                break  # a clean grasp is in hand: refining it is not worth the compute
            count = self.samples - (len(seeds) if iteration == 0 else 0)
            vectors = mean + rng.normal(size=(max(count, 0), 4)) * std
            # Exploration: a third of the fresh samples try a table angle drawn all round.
            explore = rng.random(len(vectors)) < (0.0 if held is not None else 1.0 / 3.0)
            vectors[explore, 0] = rng.uniform(lo[0], hi[0], size=int(explore.sum()))
            vectors = np.clip(vectors, lo, hi)
            evaluated.extend(
                self._simulate(blob, self._plan(v), steps, conventional) for v in vectors
            )
            ranked = sorted(evaluated, key=lambda r: -r.score)
            elite = np.array([self._vector(r.plan) for r in ranked[: self.elites]])
            mean = elite.mean(axis=0)
            std = np.maximum(elite.std(axis=0), std * 0.5)

        best = max(evaluated, key=lambda r: r.score)
        self.last_rollouts = evaluated
        self._incumbent, self._scene, self._last_t = best.plan, key, t
        if held is None:
            self._held_turn = best.plan.turntable
        return best.plan

    def control(self, obs: Observation) -> np.ndarray:
        world = require_world(obs, self.tier)
        plan = self.plan(world)
        return approach_control(world, np.asarray(obs.state, dtype=np.float64), plan)
