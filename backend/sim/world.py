"""The physics world: a turntable with a wall, red clutter, a yellow goal disc and the arm (pymunk).

SI units throughout. Top view, so there is no gravity in the plane: every object is coupled to the
turntable by a pivot joint and a gear joint whose forces are capped at Coulomb friction
(mu * m * g, and the matching torque), as gym-pusht couples its blocks to the ground.

The physics runs in the turntable's frame: there the table is pymunk's static body (so the
friction joints are exactly gym-pusht's), the wall is a circle about the axis (the same in every
frame), and turning the table by φ is the arm turning by -φ about the table's centre. Objects are
therefore carried exactly, with no integration drift; world-frame poses are the table-frame ones
rotated by φ. The arm (shaft and palm) and its two fingers are kinematic bodies moved along the
commanded path at every substep, with their velocities set so contacts push objects properly.

Objects never leave the table. Three things make sure of it:
- the wall is thick (capsule segments 10 cm deep) so nothing tunnels through it in one substep;
- substeps are chosen per control step so that no point of the arm, and no point carried by the
  turntable, travels more than MAX_SUBSTEP_TRAVEL in one substep (no tunnelling through objects);
- a kinematic arm can still squeeze a body into the wall with unbounded force (and shoot it
  off like a pressed watermelon seed), so bodies near both the wall and the arm's path have
  their speed capped at MAX_BODY_SPEED at every substep, every body's at the end of each control
  step, and after every control step any body reaching past the wall's inner face is moved back
  inside and loses its outward velocity (tests/sim/test_containment.py checks the invariant
  over many random, hostile episodes, and that pymunk alone would break it).

Known limit: while a body is squeezed against the wall the kinematic arm overlaps it (by up to a
few centimetres) instead of stalling; the body stays on the table but that contact is not
physical. Copies (`copy()`) agree with each other bit for bit, not always with their original.
"""

from __future__ import annotations

import copy
import math
import os
from operator import attrgetter
from types import SimpleNamespace
from typing import Any

import numpy as np
import pymunk
import pymunk.batch

from backend.sim import limits, robot
from backend.sim.config import SceneConfig
from backend.sim.outcome import TOUCH_TOLERANCE, Outcome, is_enclosed
from backend.sim.outcome import outcome as judge_outcome
from backend.sim.shapes import get_shape, polygon_area

# The world's hot loop calls chipmunk's C functions directly: pymunk's wrappers cost more than the
# physics there. That is pymunk's private API (pymunk._chipmunk.lib, on objects' _body, _space and
# _shape), so it is used only on the pymunk versions it was checked on; anywhere else, or with
# LADDER_PYMUNK_PUBLIC=1, the same calls go through pymunk's public attributes (same physics,
# slower: benchmarks/sim.py).
PYMUNK_PRIVATE_API_VERSIONS: tuple[str, ...] = ("7.3.1", "7.4.0")


def _set(name: str) -> Any:
    def set_attribute(obj: Any, value: Any) -> None:
        setattr(obj, name, value)

    return set_attribute


_PUBLIC_CHIPMUNK = SimpleNamespace(
    body=lambda body: body,
    space=lambda space: space,
    shape=lambda shape: shape,
    cpBodyGetVelocity=attrgetter("velocity"),
    cpBodySetVelocity=_set("velocity"),
    cpBodyGetAngularVelocity=attrgetter("angular_velocity"),
    cpBodySetAngularVelocity=_set("angular_velocity"),
    cpBodySetPosition=_set("position"),
    cpBodySetAngle=_set("angle"),
    cpShapeSetFriction=_set("friction"),
    cpShapeSetFilter=_set("filter"),
    cpSpaceStep=lambda space, dt: space.step(dt),
)


def _chipmunk() -> SimpleNamespace:
    """The calls the world makes: chipmunk's own where allowed, else _PUBLIC_CHIPMUNK's."""
    if (
        pymunk.version not in PYMUNK_PRIVATE_API_VERSIONS
        or os.environ.get("LADDER_PYMUNK_PUBLIC") == "1"
    ):
        return _PUBLIC_CHIPMUNK
    try:
        from pymunk._chipmunk import lib
    except ImportError:
        return _PUBLIC_CHIPMUNK
    return SimpleNamespace(
        body=attrgetter("_body"),
        space=attrgetter("_space"),
        shape=attrgetter("_shape"),
        **{name: getattr(lib, name) for name in vars(_PUBLIC_CHIPMUNK) if name.startswith("cp")},
    )


_cp = _chipmunk()
USES_PYMUNK_PRIVATE_API: bool = _cp is not _PUBLIC_CHIPMUNK

DT_CONTROL: float = 0.5  # simulated seconds per control step: slow, quasi-static pushing
MAX_SUBSTEP_TRAVEL: float = 0.012  # metres any arm or carried point may move in one substep
MIN_SUBSTEPS: int = 2
MAX_SUBSTEPS: int = 32
AREAL_DENSITY: float = 20.0  # kg/m^2 of the extruded objects' footprint
TABLE_FRICTION: float = 0.5  # Coulomb coefficient between objects and the turntable
GRAVITY: float = 9.81
SHAPE_FRICTION: float = 0.7  # pymunk multiplies the two shapes' values: 0.49 between objects
SOLVER_ITERATIONS: int = 10
# Bodies may press this far into the wall (solver slop) before they are put back inside.
CONTAINMENT_TOLERANCE: float = 0.002
# The arm's fastest point moves about 0.57 m/s relative to the table (finger tips at full reach
# and a turning table); bodies leave a control step no faster than this.
MAX_BODY_SPEED: float = 0.6  # m/s
MAX_BODY_SPIN: float = 10.0  # rad/s
WALL_GUARD_MARGIN: float = 0.04  # bodies this close to the wall get per-substep speed caps
WALL_SEGMENTS: int = 32
WALL_DEPTH: float = 0.10  # capsule diameter of the wall's segments
SHAFT_BACK_LENGTH: float = 0.85  # the physical shaft reaches back past the base (outside the table)
# Collision categories. Contacts between the kinematic arm parts and the static wall, or among the
# arm parts, have infinite mass on both sides and change nothing, but chipmunk would still run
# the narrow phase for them at every substep (the long shaft crosses the wall): filter them out.
_WALL_FILTER = pymunk.ShapeFilter(categories=0b001, mask=0b100)
_ARM_FILTER = pymunk.ShapeFilter(categories=0b010, mask=0b100)
_OBJECT_FILTER = pymunk.ShapeFilter(categories=0b100)

_JL_LO = limits.JOINT_LIMITS[:, 0]
_JL_HI = limits.JOINT_LIMITS[:, 1]
# The same bounds as Python floats: a control step works on four scalars, where numpy's
# per-call overhead costs more than the arithmetic.
_CLIP_ROWS = tuple(
    zip(
        (-limits.STEP_BOUNDS).tolist(),
        limits.STEP_BOUNDS.tolist(),
        _JL_LO.tolist(),
        _JL_HI.tolist(),
        strict=True,
    )
)
_BASE_X, _BASE_Y = (float(v) for v in limits.ARM_BASE)
_HALF_FINGER_OFFSET = robot.FINGER_WIDTH / 2.0
_HALF_FINGER_LENGTH = robot.FINGER_LENGTH / 2.0
_ZERO = (0.0, 0.0)
# The gripper (palm and fingers) lies in the box [-PALM_DEPTH, FINGER_LENGTH] x +-PALM_WIDTH/2
# of its own frame. A goal centre farther than the box's half diagonal plus the touch tolerance
# from the box's centre neither touches nor is enclosed (1 mm spare for rounding).
_GRIPPER_BOX_MIDDLE = (robot.FINGER_LENGTH - robot.PALM_DEPTH) / 2.0
_GRIPPER_CLEARANCE = (
    math.hypot((robot.FINGER_LENGTH + robot.PALM_DEPTH) / 2.0, robot.PALM_WIDTH / 2.0)
    + TOUCH_TOLERANCE
    + 0.001
)
_BATCH_FIELDS = (
    pymunk.batch.BodyFields.POSITION
    | pymunk.batch.BodyFields.ANGLE
    | pymunk.batch.BodyFields.VELOCITY
    | pymunk.batch.BodyFields.ANGULAR_VELOCITY
)


def _batch_columns() -> list[int] | None:
    """Where pymunk.batch puts [x, y, angle, vx, vy, spin] in a row of _BATCH_FIELDS (7.3.1: in
    that order; 7.4 writes the angle first): read once from a probe body; None when in order."""
    space, probe = pymunk.Space(), pymunk.Body(1.0, 1.0)
    probe.position, probe.angle, probe.velocity, probe.angular_velocity = (1, 2), 3, (4, 5), 6
    space.add(probe)
    buf = pymunk.batch.Buffer()
    pymunk.batch.get_space_bodies(space, _BATCH_FIELDS, buf)
    row = np.frombuffer(buf.float_buf(), dtype=np.float64).tolist()
    columns = [row.index(float(v)) for v in range(1, 7)]
    return None if columns == list(range(6)) else columns


_BATCH_COLUMNS = _batch_columns()


def _validated_control(control: np.ndarray) -> list[float]:
    c = np.asarray(control, dtype=np.float64)
    if c.shape != (4,):
        raise ValueError(
            f"control must have shape (4,) {limits.CONTROL_NAMES}, got shape {c.shape}"
        )
    values = c.tolist()
    bad = [
        name for name, v in zip(limits.CONTROL_NAMES, values, strict=True) if not math.isfinite(v)
    ]
    if bad:
        raise ValueError(f"control has a non-finite component: {', '.join(bad)} ({values})")
    return values


def _cap_body_speed(c: Any) -> None:
    """Cap a body's speed and spin (its _cp.body handle) at MAX_BODY_SPEED and MAX_BODY_SPIN."""
    v = _cp.cpBodyGetVelocity(c)
    speed = math.hypot(v.x, v.y)
    if speed > MAX_BODY_SPEED:
        k = MAX_BODY_SPEED / speed
        _cp.cpBodySetVelocity(c, (v.x * k, v.y * k))
    w = _cp.cpBodyGetAngularVelocity(c)
    if abs(w) > MAX_BODY_SPIN:
        _cp.cpBodySetAngularVelocity(c, math.copysign(MAX_BODY_SPIN, w))


def _table_frame_arm_axis(state: np.ndarray) -> tuple[float, float, float, float]:
    """The arm's base and finger-tip points (bx, by, tx, ty) for a state, in the table's frame."""
    r, ext, _, phi = state.tolist()
    rot = r - phi
    bx, by = _rotate(limits.ARM_BASE, -phi)
    reach = ext + robot.FINGER_LENGTH
    return bx, by, bx - reach * math.sin(rot), by + reach * math.cos(rot)


def _point_segment_distance(x: float, y: float, ax: float, ay: float, bx: float, by: float):
    """Distance from the point (x, y) to the segment from (ax, ay) to (bx, by)."""
    dx, dy = bx - ax, by - ay
    t = ((x - ax) * dx + (y - ay) * dy) / max(dx * dx + dy * dy, 1e-12)
    t = min(max(t, 0.0), 1.0)
    return math.hypot(x - ax - t * dx, y - ay - t * dy)


def _rotate(p: tuple[float, float], angle: float) -> tuple[float, float]:
    c, s = math.cos(angle), math.sin(angle)
    return (c * p[0] - s * p[1], s * p[0] + c * p[1])


def _table_frame_arm_pose(
    rotation: float, extension: float, gripper: float, turntable: float
) -> tuple[float, float, float, float, float, float]:
    """Kinematic body positions (arm x, y, left finger x, y, right finger x, y) for a state, in
    the table's frame (the world turned by -φ).

    The arm body's origin is the palm's front-face centre, each finger body's origin the finger's
    centre; all three have angle θ - φ. Turning by -φ maps the base to R(-φ) base and the arm's
    direction d(θ) to d(θ - φ). Plain floats: this runs once per substep, where numpy's per-call
    overhead would cost several times the arithmetic.
    """
    rot = rotation - turntable
    ca, sa = math.cos(rot), math.sin(rot)
    cp, sp = math.cos(turntable), math.sin(turntable)
    px = _BASE_X * cp + _BASE_Y * sp - extension * sa  # palm = R(-φ) base + r d
    py = -_BASE_X * sp + _BASE_Y * cp + extension * ca
    mx = px - _HALF_FINGER_LENGTH * sa
    my = py + _HALF_FINGER_LENGTH * ca
    off = gripper / 2.0 + _HALF_FINGER_OFFSET  # along the left normal n = (-cos, -sin)
    return px, py, mx - off * ca, my - off * sa, mx + off * ca, my + off * sa


def _set_surface(shapes: list[pymunk.Shape], shape_filter: pymunk.ShapeFilter) -> None:
    """Friction, no bounce (chipmunk's default elasticity is 0) and the collision filter, set
    through _cp: pymunk's attribute setters cost more than the world's own set-up."""
    for s in shapes:
        c = _cp.shape(s)
        _cp.cpShapeSetFriction(c, SHAPE_FRICTION)
        _cp.cpShapeSetFilter(c, shape_filter)


def _box(x0: float, x1: float, y0: float, y1: float) -> list[tuple[float, float]]:
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


class World:
    """One episode's physics. `state` is [rotation, extension, gripper, turntable] (float64)."""

    def __init__(self, config: SceneConfig, *, substeps: int | None = None) -> None:
        """substeps: a fixed number of physics substeps per control step, or None (the default)
        to choose them from how far the arm and turntable move (see MAX_SUBSTEP_TRAVEL)."""
        if not isinstance(config, SceneConfig):
            raise ValueError(f"config must be a SceneConfig, got {type(config).__name__}")
        if substeps is not None and (not isinstance(substeps, int) or substeps < 1):
            raise ValueError(f"substeps must be a positive int or None, got {substeps!r}")
        if not (config.goal_radius > 0 and math.isfinite(config.goal_radius)):
            raise ValueError(f"goal_radius must be positive, got {config.goal_radius}")
        self.config = config
        self.substeps = substeps
        self._state = limits.INITIAL_STATE.astype(np.float64).copy()
        self._t = 0
        self._build_space()

    # --- construction -------------------------------------------------------------------------

    def _build_space(self) -> None:
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.iterations = SOLVER_ITERATIONS
        space.collision_slop = 0.0005  # pymunk's default (0.1) is in pixels-sized units
        self._space = space

        self._add_wall()
        self._add_arm()

        cfg = self.config
        # The config is in the world frame at the initial turntable angle.
        phi0 = float(self._state[3])
        self._goal = self._add_object(
            [None], _rotate((cfg.goal_x, cfg.goal_y), -phi0), -phi0, circle_radius=cfg.goal_radius
        )
        self._clutter_bodies: list[pymunk.Body] = []
        local_parts: list[np.ndarray] = []
        part_owner: list[int] = []
        self._bound_radii = np.empty(len(cfg.clutter))
        for i, obj in enumerate(cfg.clutter):
            if not (obj.scale > 0 and math.isfinite(obj.scale)):
                raise ValueError(f"clutter object {i} ({obj.shape}) has invalid scale {obj.scale}")
            parts = [
                np.asarray(p, dtype=np.float64) * obj.scale for p in get_shape(obj.shape).parts
            ]
            body = self._add_object(parts, _rotate((obj.x, obj.y), -phi0), obj.angle - phi0)
            self._clutter_bodies.append(body)
            local_parts.extend(parts)
            part_owner.extend([i] * len(parts))
            self._bound_radii[i] = float(np.max(np.linalg.norm(np.concatenate(parts), axis=1)))
        # Every clutter vertex in body coordinates, for vectorised rendering and containment.
        self._part_sizes = np.array([len(p) for p in local_parts], dtype=np.int64)
        self._local_vertices = (
            np.concatenate(local_parts) if local_parts else np.zeros((0, 2), dtype=np.float64)
        )
        self._vertex_owner = np.repeat(np.array(part_owner, dtype=np.int64), self._part_sizes)
        # Whole outlines (possibly non-convex), one polygon per object: cheaper to draw.
        outlines = [get_shape(o.shape).outline * o.scale for o in cfg.clutter]
        self._outline_sizes = np.array([len(p) for p in outlines], dtype=np.int64)
        self._outline_vertices = (
            np.concatenate(outlines) if outlines else np.zeros((0, 2), dtype=np.float64)
        )
        self._outline_owner = np.repeat(np.arange(len(outlines)), self._outline_sizes)
        owners = np.arange(len(cfg.clutter))
        self._body_vertex_starts = np.searchsorted(self._vertex_owner, owners).tolist()
        self._body_vertex_ends = np.searchsorted(self._vertex_owner, owners, side="right").tolist()
        self._bound_all = np.concatenate([[cfg.goal_radius], self._bound_radii])
        self._bodies = (self._goal, *self._clutter_bodies)  # the rows of _dynamics, in order
        self._dyn: np.ndarray | None = None  # cached body rows, see _dynamics
        self._batch_rows: np.ndarray | None = None
        self._set_arm_pose(self._state)

    def _add_wall(self) -> None:
        # Capsules whose inner side, at the chords' midpoints, lies on WALL_INNER_RADIUS.
        half = WALL_DEPTH / 2.0
        rc = (robot.WALL_INNER_RADIUS + half) / math.cos(math.pi / WALL_SEGMENTS)
        angles = np.linspace(0.0, 2.0 * math.pi, WALL_SEGMENTS + 1)
        pts = [(rc * math.cos(a), rc * math.sin(a)) for a in angles]
        static = self._space.static_body
        segments = [
            pymunk.Segment(static, a, b, half) for a, b in zip(pts[:-1], pts[1:], strict=True)
        ]
        _set_surface(segments, _WALL_FILTER)
        self._space.add(*segments)

    def _add_arm(self) -> None:
        kin = pymunk.Body.KINEMATIC
        self._arm = pymunk.Body(body_type=kin)
        self._fingers = (pymunk.Body(body_type=kin), pymunk.Body(body_type=kin))
        # Body frames: local +y runs along the arm, local -x is the arm's left.
        pw, sw = robot.PALM_WIDTH / 2.0, robot.SHAFT_WIDTH / 2.0
        fw, fl = robot.FINGER_WIDTH / 2.0, robot.FINGER_LENGTH / 2.0
        shapes = [
            pymunk.Poly(self._arm, _box(-pw, pw, -robot.PALM_DEPTH, 0.0)),
            pymunk.Poly(self._arm, _box(-sw, sw, -SHAFT_BACK_LENGTH, -robot.PALM_DEPTH)),
            pymunk.Poly(self._fingers[0], _box(-fw, fw, -fl, fl)),
            pymunk.Poly(self._fingers[1], _box(-fw, fw, -fl, fl)),
        ]
        _set_surface(shapes, _ARM_FILTER)
        self._space.add(self._arm, *self._fingers, *shapes)
        self._arm_bodies = (self._arm, *self._fingers)

    def _add_object(
        self,
        parts: list,
        position: tuple[float, float],
        angle: float,
        *,
        circle_radius: float | None = None,
    ) -> pymunk.Body:
        if circle_radius is not None:
            area = math.pi * circle_radius**2
            mass = AREAL_DENSITY * area
            moment = pymunk.moment_for_circle(mass, 0.0, circle_radius)
        else:
            areas = [abs(polygon_area(p)) for p in parts]
            area = sum(areas)
            mass = AREAL_DENSITY * area
            vertex_lists = [p.tolist() for p in parts]
            moment = sum(
                pymunk.moment_for_poly(AREAL_DENSITY * a, v)
                for a, v in zip(areas, vertex_lists, strict=True)
            )
        body = pymunk.Body(mass, moment)
        body.position = (float(position[0]), float(position[1]))
        body.angle = float(angle)
        if circle_radius is not None:
            shapes = [pymunk.Circle(body, circle_radius)]
        else:
            shapes = [pymunk.Poly(body, v) for v in vertex_lists]
        _set_surface(shapes, _OBJECT_FILTER)
        # Top-down friction with the table (static in its own frame): velocity-level joints whose
        # force is capped, so they only brake the body's motion over the table.
        table = self._space.static_body
        pivot = pymunk.PivotJoint(table, body, (0.0, 0.0), (0.0, 0.0))
        pivot.max_bias = 0.0
        pivot.max_force = TABLE_FRICTION * mass * GRAVITY
        gear = pymunk.GearJoint(table, body, 0.0, 1.0)
        gear.max_bias = 0.0
        # Torque of uniform friction over a disc of the same area: (2/3) mu m g R.
        gear.max_force = TABLE_FRICTION * mass * GRAVITY * (2.0 / 3.0) * math.sqrt(area / math.pi)
        self._space.add(body, *shapes, pivot, gear)
        return body

    # --- state --------------------------------------------------------------------------------

    @property
    def state(self) -> np.ndarray:
        """[rotation, extension, gripper, turntable], float64 (a fresh copy)."""
        return self._state.copy()

    @property
    def t(self) -> int:
        """Control steps taken since the start of the episode."""
        return self._t

    @property
    def goal_radius(self) -> float:
        return float(self.config.goal_radius)

    def _dynamics(self) -> np.ndarray:
        """Rows [x, y, angle, vx, vy, spin] of the goal then each clutter body (table frame).

        Read from chipmunk in one batched call and cached until the bodies change.
        """
        if self._dyn is None:
            if self._batch_rows is None:
                buf = pymunk.batch.Buffer()
                pymunk.batch.get_space_bodies(self._space, pymunk.batch.BodyFields.BODY_ID, buf)
                ids = np.frombuffer(buf.int_buf(), dtype=np.uintp).tolist()
                row = {body_id: k for k, body_id in enumerate(ids)}
                bodies = (self._goal, *self._clutter_bodies)
                self._batch_rows = np.array([row[b.id] for b in bodies], dtype=np.intp)
            buf = pymunk.batch.Buffer()
            pymunk.batch.get_space_bodies(self._space, _BATCH_FIELDS, buf)
            data = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(-1, 6)
            if _BATCH_COLUMNS is None:
                self._dyn = data[self._batch_rows]  # fancy indexing: a copy we own
            else:
                self._dyn = data[np.ix_(self._batch_rows, _BATCH_COLUMNS)]
        return self._dyn

    def goal_position(self) -> np.ndarray:
        """The goal disc's centre in the world frame."""
        x, y = self._dynamics()[0, :2].tolist()
        return np.array(_rotate((x, y), float(self._state[3])))

    def clutter_poses(self) -> list[tuple[str, np.ndarray, float]]:
        """(shape name, centroid xy, angle) of every clutter object in the world frame."""
        phi = float(self._state[3])
        rows = self._dynamics()[1:, :3].tolist()
        return [
            (obj.shape, np.array(_rotate((x, y), phi)), a + phi)
            for obj, (x, y, a) in zip(self.config.clutter, rows, strict=True)
        ]

    def _clutter_vertices(self, phi: float, outlines: bool = False) -> np.ndarray:
        """All clutter vertices (V, 2), of the convex parts or of the outlines, in the frame
        turned by phi from the table's own frame."""
        local = self._outline_vertices if outlines else self._local_vertices
        owner = self._outline_owner if outlines else self._vertex_owner
        if not self._clutter_bodies:
            return np.zeros((0, 2))
        pose = self._dynamics()[1:, :3]
        x, y, a = pose[:, 0], pose[:, 1], pose[:, 2] + phi
        if phi != 0.0:
            cp, sp = math.cos(phi), math.sin(phi)
            x, y = cp * x - sp * y, sp * x + cp * y
        c, s = np.cos(a)[owner], np.sin(a)[owner]
        lx, ly = local[:, 0], local[:, 1]
        out = np.empty_like(local)
        out[:, 0] = c * lx - s * ly + x[owner]
        out[:, 1] = s * lx + c * ly + y[owner]
        return out

    def clutter_world_vertices(self) -> tuple[np.ndarray, np.ndarray]:
        """All clutter parts' vertices in world coordinates (V, 2) and each part's vertex count."""
        return self._clutter_vertices(float(self._state[3])), self._part_sizes

    def clutter_world_outlines(self) -> tuple[np.ndarray, np.ndarray]:
        """Every clutter object's whole outline (possibly non-convex) in world coordinates:
        vertices (V, 2) one object after another, and each object's vertex count."""
        return self._clutter_vertices(float(self._state[3]), outlines=True), self._outline_sizes

    def clutter_polygons(self) -> list[np.ndarray]:
        """Every clutter object's convex parts in world coordinates, (n_i, 2) each."""
        verts, sizes = self.clutter_world_vertices()
        return np.split(verts, np.cumsum(sizes)[:-1]) if len(sizes) else []

    def outcome(self) -> Outcome:
        """0/1/2 for the current state (see backend.sim.outcome)."""
        goal = self.goal_position()
        if self._goal_clear_of_gripper(goal):
            return Outcome.NO_TOUCH
        # Clutter only matters once the goal is between the fingers: skip the polygons otherwise.
        enclosed = is_enclosed(goal, self.goal_radius, self._state)
        clutter = self.clutter_polygons() if enclosed else ()
        return judge_outcome(goal, self.goal_radius, self._state, clutter)

    def _goal_clear_of_gripper(self, goal: np.ndarray) -> bool:
        """Whether the goal disc is too far from the gripper to touch it: the judge's answer is
        then NO_TOUCH, found here without it (most steps of most episodes end so)."""
        rot, ext = float(self._state[0]), float(self._state[1])
        sx, cx = math.sin(rot), math.cos(rot)
        bx, by = limits.ARM_BASE
        along = ext + _GRIPPER_BOX_MIDDLE  # the gripper's bounding box centre, along the arm
        dx, dy = float(goal[0]) - (bx - along * sx), float(goal[1]) - (by + along * cx)
        return dx * dx + dy * dy > (self.goal_radius + _GRIPPER_CLEARANCE) ** 2

    # --- dynamics -----------------------------------------------------------------------------

    @staticmethod
    def _travel(old: list[float], delta: list[float]) -> float:
        """A bound on how far any arm point moves over the table in one control step: rotation
        sweeps the finger tips at reach r + L, and the turntable carries the wall's edge."""
        reach = max(old[1], old[1] + delta[1]) + robot.FINGER_LENGTH
        return (
            abs(delta[0]) * reach
            + abs(delta[1])
            + abs(delta[2]) / 2.0
            + abs(delta[3]) * robot.WALL_INNER_RADIUS
        )

    def _substeps_for(self, travel: float) -> int:
        if self.substeps is not None:
            return self.substeps
        return int(min(max(math.ceil(travel / MAX_SUBSTEP_TRAVEL), MIN_SUBSTEPS), MAX_SUBSTEPS))

    def _set_arm_pose(self, state: np.ndarray, pose: tuple[float, ...] | None = None) -> None:
        """Put the kinematic bodies exactly on `state`'s pose (table frame), at rest."""
        values = state.tolist()
        if pose is None:
            pose = _table_frame_arm_pose(*values)
        angle = values[0] - values[3]
        for k, body in enumerate(self._arm_bodies):
            c = _cp.body(body)
            _cp.cpBodySetPosition(c, pose[2 * k : 2 * k + 2])
            _cp.cpBodySetAngle(c, angle)
            _cp.cpBodySetVelocity(c, _ZERO)
            _cp.cpBodySetAngularVelocity(c, 0.0)

    def step(self, control: np.ndarray) -> None:
        """Apply one PHYSICAL control [Δθ, Δr, Δg, Δφ] (clipped to the step bounds and joints)."""
        control_values = _validated_control(control)
        old = self._state
        old_values = old.tolist()
        # Clip to the step bounds, then to the joint limits (as np.clip twice, on scalars).
        new_values = [
            min(max(o + min(max(c, neg), pos), lo), hi)
            for o, c, (neg, pos, lo, hi) in zip(old_values, control_values, _CLIP_ROWS, strict=True)
        ]
        delta_values = [b - a for a, b in zip(old_values, new_values, strict=True)]
        travel = self._travel(old_values, delta_values)
        n = self._substeps_for(travel)
        dt = DT_CONTROL / n

        new = np.array(new_values)
        guarded = self._bodies_near_the_wall_and_the_arm(old, new, travel)
        # The arm's pose at the start and end of every substep, along a straight line in state
        # space, and the kinematic bodies' velocities that carry them from one to the next.
        o0, o1, o2, o3 = old_values
        d0, d1, d2, d3 = delta_values
        poses = [_table_frame_arm_pose(*old_values)]
        for k in range(1, n):
            f = k / n
            poses.append(_table_frame_arm_pose(o0 + f * d0, o1 + f * d1, o2 + f * d2, o3 + f * d3))
        poses.append(_table_frame_arm_pose(*new_values))
        vel = [
            [(b - a) / dt for a, b in zip(p0, p1, strict=True)]
            for p0, p1 in zip(poses[:-1], poses[1:], strict=True)
        ]
        # In the table's frame the arm turns by Δθ about its base and by -Δφ about the centre.
        omega = (delta_values[0] - delta_values[3]) / DT_CONTROL
        arm, left, right = (_cp.body(b) for b in self._arm_bodies)
        for b in (arm, left, right):
            _cp.cpBodySetAngularVelocity(b, omega)
        # The hot loop: chipmunk's own calls where allowed (PYMUNK_PRIVATE_API_VERSIONS).
        space, step = _cp.space(self._space), _cp.cpSpaceStep
        set_velocity = _cp.cpBodySetVelocity
        for v in vel:
            # Capping before a substep is what a position_func would do inside it (chipmunk
            # integrates positions first), without a Python callback from C per body.
            for g in guarded:
                _cap_body_speed(g)
            set_velocity(arm, v[0:2])
            set_velocity(left, v[2:4])
            set_velocity(right, v[4:6])
            step(space, dt)
        self._dyn = None

        self._state = new
        self._set_arm_pose(new, poses[-1])  # exactly on the commanded pose, at rest
        self._contain()
        self._cap_speeds()
        self._t += 1

    def _contain(self) -> None:
        """Put any body that reached past the wall's inner face back inside (see module doc)."""
        limit = robot.WALL_INNER_RADIUS + CONTAINMENT_TOLERANCE
        dyn = self._dynamics()
        centre_r = np.hypot(dyn[:, 0], dyn[:, 1])
        # A body's farthest point is within its bounding circle: only those can be out.
        suspects = np.flatnonzero(centre_r + self._bound_all > limit).tolist()
        if not suspects:
            return
        rows = dyn[:, :3].tolist()
        moved = False
        for i in suspects:
            if i == 0:  # the goal disc: its farthest point is along its centre's radius
                far = dyn[0:1, :2] * ((centre_r[0] + self.goal_radius) / centre_r[0])
                moved |= self._push_inside(self._goal, far)
                continue
            lo, hi = self._body_vertex_starts[i - 1], self._body_vertex_ends[i - 1]
            x, y, a = rows[i]
            c, s = math.cos(a), math.sin(a)
            verts = self._local_vertices[lo:hi] @ np.array([[c, s], [-s, c]]) + (x, y)
            moved |= self._push_inside(self._clutter_bodies[i - 1], verts)
        if moved:
            self._dyn = None

    def _bodies_near_the_wall_and_the_arm(
        self, old: np.ndarray, new: np.ndarray, travel: float
    ) -> list[Any]:
        """Bodies by the wall can be squeezed between it and the arm, which shoots them off
        (a watermelon seed pressed by an unstoppable finger): their speed is capped at every
        substep. Only bodies near both the wall and the arm's path pay for that; returns their
        chipmunk bodies."""
        dyn = self._dynamics()
        near = np.hypot(dyn[:, 0], dyn[:, 1]) + self._bound_all > (
            robot.WALL_INNER_RADIUS - WALL_GUARD_MARGIN
        )
        if not near.any():
            return []
        axes = (_table_frame_arm_axis(old), _table_frame_arm_axis(new))
        slack = robot.PALM_WIDTH / 2.0 + WALL_GUARD_MARGIN + travel
        xy = dyn[:, :2].tolist()
        bounds = self._bound_all.tolist()
        guarded = []
        for i in np.flatnonzero(near).tolist():
            x, y = xy[i]
            reach = bounds[i] + slack
            if any(_point_segment_distance(x, y, *axis) < reach for axis in axes):
                guarded.append(_cp.body(self._bodies[i]))
        return guarded

    def _cap_speeds(self) -> None:
        """Clamp body speeds to what the arm can give them: a body squeezed between the kinematic
        arm and the wall can be shot off by the solver, and must not carry that into the next
        step."""
        dyn = self._dynamics()
        fast = (np.hypot(dyn[:, 3], dyn[:, 4]) > MAX_BODY_SPEED) | (
            np.abs(dyn[:, 5]) > MAX_BODY_SPIN
        )
        if not fast.any():
            return
        for i in np.flatnonzero(fast).tolist():
            _cap_body_speed(_cp.body(self._bodies[i]))
        self._dyn = None

    def _push_inside(self, body: pymunk.Body, verts: np.ndarray) -> bool:
        limit = robot.WALL_INNER_RADIUS
        if np.hypot(verts[:, 0], verts[:, 1]).max() - limit <= CONTAINMENT_TOLERANCE / 2.0:
            return False  # the common case, the loop's first test below, without its set-up
        shift = np.zeros(2)
        for _ in range(4):  # moving along one vertex's radius can leave another slightly out
            v = verts + shift
            radii = np.hypot(v[:, 0], v[:, 1])
            k = int(np.argmax(radii))
            excess = radii[k] - limit
            if excess <= CONTAINMENT_TOLERANCE / 2.0:
                break
            shift -= v[k] / radii[k] * (excess + 1e-5)
        if not shift.any():
            return False
        p = body.position
        body.position = (p.x + float(shift[0]), p.y + float(shift[1]))
        # Drop the outward part of its velocity so it does not press straight back out.
        out = -shift / np.linalg.norm(shift)
        vx, vy = body.velocity
        vn = vx * out[0] + vy * out[1]
        if vn > 0:
            body.velocity = (vx - vn * out[0], vy - vn * out[1])
        self._space.reindex_shapes_for_body(body)
        return True

    # --- copies and snapshots -----------------------------------------------------------------

    def copy(self) -> World:
        """An independent deep copy (pymunk space and contact cache), for look-ahead.

        Copies of one world stepped with the same controls agree bit for bit with each other.
        The copy's contact cache may be ordered differently from the original's, so in
        cluttered contact a copy and its original can part ways after some steps: plan on
        copies, compare copies with copies.
        """
        twin = copy.deepcopy(self)
        twin._batch_rows = None  # chipmunk's body order is looked up afresh in the copy
        twin._dyn = None
        return twin

    def snapshot(self) -> dict[str, Any]:
        """JSON-serialisable: config, state, step count and every dynamic body's motion.

        Restoring with `from_snapshot` resumes from the same poses and velocities; pymunk's
        contact cache is not part of it, so later steps may differ in the last digits from a
        world that was never snapshotted (use `copy()` for exact look-ahead).
        """

        phi = float(self._state[3])

        def body(b: pymunk.Body) -> dict[str, Any]:
            # World frame; between control steps the table is at rest, so velocities just turn.
            return {
                "position": list(_rotate(tuple(b.position), phi)),
                "angle": b.angle + phi,
                "velocity": list(_rotate(tuple(b.velocity), phi)),
                "angular_velocity": b.angular_velocity,
            }

        return {
            "version": 1,
            "config": self.config.to_dict(),
            "substeps": self.substeps,
            "state": self._state.tolist(),
            "t": self._t,
            "goal": body(self._goal),
            "clutter": [body(b) for b in self._clutter_bodies],
        }

    @classmethod
    def from_snapshot(cls, data: dict[str, Any]) -> World:
        """Rebuild a world from `snapshot()` output (e.g. after a JSON round trip)."""
        try:
            config = SceneConfig.from_dict(data["config"])
            state = np.asarray(data["state"], dtype=np.float64)
            bodies = [data["goal"], *data["clutter"]]
            t = int(data["t"])
        except (KeyError, TypeError) as e:
            raise ValueError(f"not a World snapshot: missing or malformed {e}") from None
        if state.shape != (4,) or not np.all(np.isfinite(state)):
            raise ValueError(f"snapshot state must be 4 finite numbers, got {data['state']!r}")
        if len(bodies) != 1 + len(config.clutter):
            raise ValueError("snapshot has a different number of bodies than its config")
        world = cls(config, substeps=data.get("substeps"))
        world._state = np.clip(state, _JL_LO, _JL_HI)
        world._t = t
        phi = float(world._state[3])
        for b, d in zip([world._goal, *world._clutter_bodies], bodies, strict=True):
            b.position = _rotate(tuple(map(float, d["position"])), -phi)
            b.angle = float(d["angle"]) - phi
            b.velocity = _rotate(tuple(map(float, d["velocity"])), -phi)
            b.angular_velocity = float(d["angular_velocity"])
            world._space.reindex_shapes_for_body(b)
        world._dyn = None
        world._set_arm_pose(world._state)
        return world
