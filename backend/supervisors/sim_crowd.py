"""The simulated crowd: a clutter-aware heuristic with human-like noise (tier "sim_crowd").

A stand-in for crowd workers in offline experiments and bots, named as simulated everywhere its
results appear. It looks at the world as a person looks at the frame: where the goal is and where
the red clutter stands (obs.world: goal position, clutter polygons; never mutated). It then does
what a sensible worker does:

1. *Go around*: the table is a turntable, so the worker picks the table angle that swings the goal
   to a side where the lane the gripper sweeps toward it is free of clutter (and short), and turns
   the table there while the arm is still retracted. Among equally clear lanes it prefers the one
   needing the least turning and the shortest reach.
2. *Reach*: rotate the base to point at the goal, then extend, tracking the goal as it moves,
   until the goal's centre sits `depth` in front of the palm between the open fingers. Clutter
   that still lies in the lane is pushed aside by the palm on the way in.
3. Hold still once the goal is between the fingers.

What it corrects is what the labelling page lets a person correct (DESIGN.md §3, "What a tier can
correct"; `corrects` = agreement.HUMAN_COMPONENTS): rotation, extension and the turntable, which
the paper's crowd did not have but the page offers, since going around is what makes a worker
clutter-aware in a world where the arm reaches only along rays from its fixed base. It never
commands the gripper: it holds the current opening and plans with it, and where it labels a
policy's roll-out the gripper component of its label is the policy's own control
(backend.supervisors.base.as_label, applied by backend.learning.rollouts).

Human-like imperfection, all drawn from one generator seeded per (seed, scene), so a given seed
gives the same labels for the same episode whatever order episodes are labelled in:
- judgement: the worker misjudges where each object stands by a couple of centimetres when
  choosing the lane, and now and then (p_no_detour) does not bother to turn the table at all;
- reaction lag: each label moves only part of the way from the previous label to the intended
  control (a first-order lag), as a person starts from the previous frame's correction;
- motor noise: Gaussian noise on rotation and extension whose size grows with the correction
  (signal-dependent, as in human motor control) over a small floor;
- lapses: with a small probability a label is a slip: rotation or extension dragged to a random
  value within its bound.
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from backend.sim import limits, robot
from backend.sim.config import SceneConfig
from backend.sim.outcome import Outcome, is_enclosed
from backend.sim.shapes import get_shape
from backend.supervisors.agreement import HUMAN_COMPONENTS
from backend.supervisors.analytical import AnalyticalSupervisor
from backend.supervisors.base import Observation, check_cost_per_demo, checked_seed
from backend.supervisors.tiers import COST_PER_DEMO

if TYPE_CHECKING:
    from backend.sim.world import World

_BASE = np.asarray(limits.ARM_BASE, dtype=np.float64)
_BOUNDS = limits.STEP_BOUNDS
_JL = limits.JOINT_LIMITS
# Half-width of the lane the palm sweeps (the palm is the gripper's widest part), plus a margin.
LANE_HALF_WIDTH: float = robot.PALM_WIDTH / 2.0 + 0.01
# Candidate table turns the worker considers, every 10 degrees all the way round.
CANDIDATE_TURNS: np.ndarray = np.radians(np.arange(-180.0, 180.0, 10.0))
# Clutter outlines are sampled this finely (metres) to judge what lies in a lane.
OUTLINE_STEP: float = 0.006
# Motor noise never vanishes entirely, even when the worker means to hold still (fraction of bound).
MOTOR_NOISE_FLOOR: float = 0.02


# --- geometry (pure) --------------------------------------------------------------------------


def rotate_points(points: np.ndarray, angle: float | np.ndarray) -> np.ndarray:
    """Points (..., 2) rotated by angle(s) about the table's centre (what a table turn does).

    With an array of K angles, returns (K, ..., 2).
    """
    p = np.asarray(points, dtype=np.float64)
    a = np.asarray(angle, dtype=np.float64)
    shape = a.shape + (1,) * (p.ndim - 1)
    c, s = np.cos(a).reshape(shape), np.sin(a).reshape(shape)
    return np.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], axis=-1)


@dataclass(frozen=True)
class OutlinePattern:
    """Where to sample a scene's clutter outlines, as indices into World.clutter_world_vertices().

    Each sample is the point a + frac * (b - a) on the edge from vertex a to vertex b of a part;
    owner is the clutter object the part belongs to. The pattern depends only on the shapes, so
    it is built once per scene and reused for every state of it.
    """

    a: np.ndarray
    b: np.ndarray
    frac: np.ndarray
    owner: np.ndarray
    n_objects: int

    def points(self, vertices: np.ndarray) -> np.ndarray:
        """The sample points (P, 2) for the world-frame vertices of one state."""
        va, vb = vertices[self.a], vertices[self.b]
        return va + self.frac[:, None] * (vb - va)


def outline_pattern(config: SceneConfig, step: float = OUTLINE_STEP) -> OutlinePattern:
    """Samples every `step` metres along every clutter part's edges (see OutlinePattern).

    Built from the shapes at their scales, in the order World lays out its clutter vertices
    (objects in config order, each object's convex parts in library order), so the pattern is
    the same whichever state of the scene it is first built for.
    """
    a_rows, b_rows, f_rows, o_rows = [], [], [], []
    first = 0
    for owner, obj in enumerate(config.clutter):
        for part in get_shape(obj.shape).parts:
            local = np.asarray(part, dtype=np.float64) * obj.scale
            idx = np.arange(first, first + len(local))
            nxt = np.roll(idx, -1)
            lengths = np.linalg.norm(np.roll(local, -1, axis=0) - local, axis=1)
            counts = np.maximum(np.ceil(lengths / step).astype(np.int64), 1)
            a_rows.append(np.repeat(idx, counts))
            b_rows.append(np.repeat(nxt, counts))
            f_rows.append(np.concatenate([np.arange(n) / n for n in counts]))
            o_rows.append(np.full(int(counts.sum()), owner))
            first += len(local)
    if not a_rows:
        empty = np.zeros(0, dtype=np.int64)
        return OutlinePattern(empty, empty, np.zeros(0), empty, 0)
    return OutlinePattern(
        a=np.concatenate(a_rows),
        b=np.concatenate(b_rows),
        frac=np.concatenate(f_rows),
        owner=np.concatenate(o_rows),
        n_objects=len(config.clutter),
    )


_PATTERNS: dict[tuple[tuple[str, float], ...], OutlinePattern] = {}


def scene_outline(world: World) -> tuple[np.ndarray, np.ndarray, int]:
    """The clutter's outline samples now: points (P, 2), owners (P,), number of objects."""
    # The pattern depends only on which shapes at which scales: exactly that is the cache key.
    key = tuple((o.shape, float(o.scale)) for o in world.config.clutter)
    pattern = _PATTERNS.get(key)
    if pattern is None:
        if len(_PATTERNS) > 256:  # a bounded cache: experiments visit a few hundred scenes
            _PATTERNS.clear()
        pattern = _PATTERNS[key] = outline_pattern(world.config)
    vertices, sizes = world.clutter_world_vertices()
    if int(np.sum(sizes)) != (int(pattern.b.max()) + 1 if len(pattern.b) else 0):
        raise ValueError("the world's clutter vertices do not match its configuration's shapes")
    return pattern.points(vertices), pattern.owner, pattern.n_objects


def grasp_target(goal_xy: np.ndarray, depth: float) -> tuple[float, float]:
    """Rotation and extension that put the goal's centre `depth` ahead of the palm, on its axis."""
    rel = np.asarray(goal_xy, dtype=np.float64) - _BASE
    return math.atan2(-rel[0], rel[1]), float(np.hypot(rel[0], rel[1])) - depth


def lane_blocking(
    goal_xy: np.ndarray,
    points: np.ndarray,
    owner: np.ndarray,
    turns: np.ndarray,
    depth: float,
    opening: float,
    n_objects: int,
) -> np.ndarray:
    """For each table turn, how much clutter the gripper would meet reaching straight for the goal.

    points, owner: the clutter's outline samples and the object each belongs to (scene_outline).
    The lane runs from the retracted palm to where the finger tips end up, LANE_HALF_WIDTH to
    each side; an object counts by the share of its outline inside the lane, plus 1 if any of it
    is there (so one object fully in the way outweighs several grazed ones), and objects that
    would end up between the fingers count double.
    Returns (K,) scores; 0 means a clear lane.
    """
    goals = rotate_points(goal_xy, turns)  # (K, 2)
    pts = rotate_points(points, turns)  # (K, P, 2)
    rel_goal = goals - _BASE
    dist = np.hypot(rel_goal[:, 0], rel_goal[:, 1])
    d = rel_goal / dist[:, None]
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)
    rel = pts - _BASE
    s = np.einsum("kpj,kj->kp", rel, d)
    u = np.einsum("kpj,kj->kp", rel, n)
    s_start = float(limits.INITIAL_STATE[1]) - robot.PALM_DEPTH
    s_palm = dist - depth  # palm front face at the end
    s_tips = s_palm + robot.FINGER_LENGTH
    in_lane = (s >= s_start) & (s <= s_tips[:, None]) & (np.abs(u) <= LANE_HALF_WIDTH)
    in_mouth = in_lane & (s >= s_palm[:, None]) & (np.abs(u) <= opening / 2.0 + 0.01)
    counts = np.bincount(owner, minlength=n_objects).astype(np.float64)
    counts[counts == 0] = 1.0
    score = np.zeros(len(turns))
    for obj in range(n_objects):
        mask = owner == obj
        share = in_lane[:, mask].sum(axis=1) / counts[obj]
        mouth = in_mouth[:, mask].any(axis=1)
        score += (share > 0) * (1.0 + share) + mouth * 1.0
    return score


def clutter_between_fingers(world: World, state: np.ndarray | None = None) -> float:
    """Metres of clutter outline between the fingers (0 = a clean grasp).

    The region is the one the outcome calls enclosed: from the palm's face to the finger tips,
    between the fingers' inner faces. Clutter there means the gripper holds clutter along with
    the goal, which closing the fingers would not grasp cleanly.
    """
    s = world.state if state is None else np.asarray(state, dtype=np.float64)
    points, _, n_objects = scene_outline(world)
    if not n_objects:
        return 0.0
    g = robot.arm_geometry(s)
    rel = points - g["palm_centre"]
    along, across = rel @ g["direction"], rel @ g["lateral"]
    inside = (along >= 0.0) & (along <= robot.FINGER_LENGTH) & (np.abs(across) <= s[2] / 2.0)
    return float(inside.sum()) * OUTLINE_STEP


# --- the approach: a plan and the noise-free feedback controller that executes it -------------


OFFSET_FADE: float = 0.12
# Goal centre ahead of the palm's face: the analytical tier's grasp depth (clear of the palm
# for the largest goal, short of the finger tips), so tiers agree where neither has reason not to.
DEFAULT_DEPTH: float = AnalyticalSupervisor.depth


TURN_TOLERANCE: float = math.radians(2.0)
ALIGN_TOLERANCE: float = math.radians(3.0)
RETRACT_CLEARANCE: float = 0.02  # the arm counts as retracted within this of its shortest reach
DEPTH_TOLERANCE: float = 0.002  # an enclosed goal this near its planned depth is where it should be


@dataclass(frozen=True)
class Approach:
    """A way to reach the goal: turn the table to `turntable`, then reach in along the arm's ray.

    turntable: the absolute table angle (rad) to reach before extending.
    aim_offset: sideways offset (m, to the arm's left) of the point aimed at while the palm is
      still far from the goal; it fades out over the last `OFFSET_FADE` metres, so the arm comes
      in from one side of the lane and ends centred on the goal.
    opening: the gripper opening (m) the plan is judged with: the current one, since the
      simulated people do not command the gripper (approach_control holds it).
    depth: where the goal's centre should end up in front of the palm's face (m).
    """

    turntable: float
    aim_offset: float = 0.0
    opening: float = 0.10
    depth: float = DEFAULT_DEPTH


def approach_control(world: World, state: np.ndarray, plan: Approach) -> np.ndarray:
    """The physical control (before noise, clipped) that carries out `plan` from this state."""
    goal = world.goal_position()
    rotation, extension, _, turntable = (float(v) for v in state)
    # control[2] stays 0: the gripper is not a simulated person's to correct (module doc).
    control = np.zeros(4)
    # A clean grasp is made (reached to the plan's depth, then held) whatever table angle the
    # plan meant to turn to: on a policy's roll-out the policy may have reached it another way,
    # and undoing it would teach letting go.
    if is_enclosed(goal, world.goal_radius, state) and world.outcome() == Outcome.ENCLOSED:
        return complete_grasp(goal, world.goal_radius, state, plan.depth)
    d_turn = plan.turntable - turntable
    if abs(d_turn) > TURN_TOLERANCE:
        # Turn the table with the arm pulled back, so the turn does not drag clutter into the goal.
        control[3] = d_turn
        if extension > _JL[1, 0] + RETRACT_CLEARANCE:
            control[1] = -extension
        return limits.clip_control(control)
    if is_enclosed(goal, world.goal_radius, state):
        return complete_grasp(goal, world.goal_radius, state, plan.depth)
    rel = goal - _BASE
    dist = float(np.hypot(*rel))
    d = rel / dist
    # The palm's face is `extension` from the base along the arm: its reach toward the goal.
    along = extension * float(-math.sin(rotation) * d[0] + math.cos(rotation) * d[1])
    remaining = max(dist - plan.depth - along, 0.0)
    fade = min(remaining / OFFSET_FADE, 1.0)
    aim = goal + np.array([-d[1], d[0]]) * plan.aim_offset * fade
    target_rot, target_ext = grasp_target(aim, plan.depth)
    target_rot = float(np.clip(target_rot, *_JL[0]))
    target_ext = float(np.clip(dist - plan.depth, *_JL[1]))
    control[0] = target_rot - rotation
    control[1] = target_ext - extension
    if abs(control[0]) > ALIGN_TOLERANCE and control[1] > 0:
        control[1] = 0.0  # line up before reaching in
    return limits.clip_control(control)


def complete_grasp(
    goal_xy: np.ndarray, goal_radius: float, state: np.ndarray, depth: float
) -> np.ndarray:
    """The control once the goal is between the fingers: reach on along the arm until its centre
    is `depth` ahead of the palm's face (not so far that the palm meets it), then hold (zeros).

    A person puts the goal well between the fingers, not just past their tips: stopping where
    the goal first counts as enclosed leaves demonstrations ending within a step (1 cm) of the
    tips, an edge no learner's reach can hold to.
    """
    palm, ahead, _ = robot.arm_frame(state)
    along = float((np.asarray(goal_xy, dtype=np.float64) - palm) @ ahead)
    control = np.zeros(4)
    depth = max(depth, goal_radius + DEPTH_TOLERANCE)
    if along > depth + DEPTH_TOLERANCE:
        control[1] = along - depth
    return limits.clip_control(control)


def clearest_approach(
    world: World,
    *,
    depth: float,
    opening: float,
    judgement_noise: float = 0.0,
    rng: np.random.Generator | None = None,
    turns: np.ndarray = CANDIDATE_TURNS,
) -> tuple[Approach, np.ndarray]:
    """The table angle whose lane to the goal is clearest (least turning, shortest reach on ties).

    judgement_noise: standard deviation (m) of the error in where a person sees each object: every
    object's outline is shifted by its own Gaussian offset before the lanes are judged, so
    objects near a lane's edge are misjudged, clear-cut cases are not. Needs rng when positive.
    Returns the plan and the scores of all candidate turns.
    """
    points, owner, n_objects = scene_outline(world)
    goal = world.goal_position()
    if judgement_noise > 0 and n_objects:
        if rng is None:
            raise ValueError("judgement_noise needs an rng")
        points = points + rng.normal(0.0, judgement_noise, size=(n_objects, 2))[owner]
    blocking = (
        lane_blocking(goal, points, owner, turns, depth, opening, n_objects)
        if n_objects
        else np.zeros(len(turns))
    )
    reach = np.hypot(*(rotate_points(goal, turns) - _BASE).T)
    turntable = float(world.state[3])
    target = np.clip(turntable + turns, *_JL[3])
    score = blocking + 0.3 * np.abs(target - turntable) / math.pi + 0.5 * reach
    best = int(np.argmin(score))
    return Approach(turntable=float(target[best]), opening=opening, depth=depth), score


# --- the supervisor ---------------------------------------------------------------------------


def scene_key(world: World) -> int:
    """A stable 32-bit key of the episode's scene (its configuration), for per-scene seeding."""
    text = json.dumps(world.config.to_dict(), sort_keys=True)
    return zlib.crc32(text.encode())


def require_world(obs: Observation, tier: str) -> World:
    if obs.world is None:
        raise ValueError(f"the {tier} supervisor needs obs.world (the physics world at the frame)")
    state = np.asarray(obs.state, dtype=np.float64)
    if state.shape != (4,) or not np.all(np.isfinite(state)):
        raise ValueError(f"state must be 4 finite numbers, got {obs.state!r}")
    return obs.world


@dataclass
class SimCrowdSupervisor:
    """Clutter-aware heuristic with human-like noise; implements base.Supervisor (see module doc).

    seed: seeds the human noise; labels are a deterministic function of (seed, scene, the frames
      labelled so far in this episode).
    motor_noise: std of the noise on rotation and extension, as a fraction of the intended
      correction (plus MOTOR_NOISE_FLOOR of the bound).
    lag: share of the previous label kept in the next (0 = no lag).
    p_lapse: probability that a label is a slip (rotation or extension set at random).
    p_no_detour: probability, per episode, that the worker skips turning the table.
    judgement_noise: std (m) of the error in where the worker sees each object when judging lanes.
    """

    seed: int = 0
    tier: str = "sim_crowd"
    corrects: ClassVar[tuple[int, ...]] = HUMAN_COMPONENTS
    cost_per_demo: float = COST_PER_DEMO["sim_crowd"]
    motor_noise: float = 0.1
    lag: float = 0.35
    p_lapse: float = 0.03
    p_no_detour: float = 0.15
    judgement_noise: float = 0.03
    depth: float = DEFAULT_DEPTH
    _rng: np.random.Generator | None = field(default=None, init=False, repr=False)
    _plan: Approach | None = field(default=None, init=False, repr=False)
    _previous: np.ndarray | None = field(default=None, init=False, repr=False)
    _last_t: int | None = field(default=None, init=False, repr=False)
    _scene: int | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        checked_seed(self.seed)
        for name in ("motor_noise", "judgement_noise"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        for name in ("lag", "p_lapse", "p_no_detour"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {value}")
        if not 0.0 < self.depth < robot.FINGER_LENGTH:
            raise ValueError(f"depth must be in (0, {robot.FINGER_LENGTH}) m, got {self.depth}")
        check_cost_per_demo(self.cost_per_demo)

    def reset(self, seed: int | None = None) -> None:
        """Forget the current episode (the next label starts a fresh one); optionally reseed."""
        if seed is not None:
            self.seed = checked_seed(seed)
        self._rng = self._plan = self._previous = self._last_t = self._scene = None

    def _start_episode(self, world: World) -> None:
        self._scene = scene_key(world)
        self._rng = np.random.default_rng([int(self.seed), self._scene])
        self._previous = None
        opening = float(world.state[2])  # held as it is: the gripper is not corrected
        if self._rng.random() < self.p_no_detour:
            turntable = float(world.state[3])
            self._plan = Approach(turntable=turntable, opening=opening, depth=self.depth)
        else:
            self._plan, _ = clearest_approach(
                world,
                depth=self.depth,
                opening=opening,
                judgement_noise=self.judgement_noise,
                rng=self._rng,
            )

    def control(self, obs: Observation) -> np.ndarray:
        world = require_world(obs, self.tier)
        t = int(world.t)
        # A new episode: the first frame, another scene, or frames not labelled in order.
        if (
            self._rng is None
            or t == 0
            or self._last_t is None
            or t != self._last_t + 1
            or scene_key(world) != self._scene
        ):
            self._start_episode(world)
        self._last_t = t
        assert self._rng is not None and self._plan is not None
        intended = approach_control(world, np.asarray(obs.state, dtype=np.float64), self._plan)
        rng = self._rng
        if self._previous is not None and self.lag > 0:
            intended = self.lag * self._previous + (1.0 - self.lag) * intended
        # Signal-dependent motor noise (bigger corrections are less precise) with a small floor.
        scale = self.motor_noise * np.abs(intended[:2]) + MOTOR_NOISE_FLOOR * _BOUNDS[:2]
        noise = rng.normal(0.0, 1.0, size=2) * scale
        slip = rng.random() < self.p_lapse
        slip_component = int(rng.integers(2))
        slip_value = rng.uniform(-1.0, 1.0) * _BOUNDS[slip_component]
        label = intended.copy()
        label[:2] += noise
        if slip:  # one degree of freedom dragged the wrong way
            label[slip_component] = slip_value
        label = limits.clip_control(label)
        self._previous = label
        return label
