"""Known-answer frames (frames with the simulated expert's answer) and quality scores.

A known-answer frame is a frame labelled by the simulated expert (backend.supervisors.sim_expert,
a physics look-ahead planner): the answer is a *simulation* result and is named so wherever it
is shown. There are two disjoint sets, by `purpose`:

- **practice** frames, for the tutorial, where a person answers them and is shown the expert's
  answer. They are `frames` rows of no roll-out (rollout_id NULL; no run holds them), numbered
  t = 0, 1, ... as built. Their answers are public, so they are never used to measure anyone.
- **quality** frames: a few frames of each real roll-out queued for people, answered by the
  simulated expert from the frame's stored world when the worker stores the roll-out
  (`answer_rollout_frames`, `add_rollout_known_answers`). They are the roll-out's own frames,
  so nothing in an assignment tells them apart (ids, t, scene, /worlds): the person labels them
  like every other frame, the labels are stored and paid as usual, and their agreement with the
  expert's answers (`plan_known_answers` when handed out, `take_known_answer_labels` at submit)
  is their **quality score** (`quality_scores`).

Assignments handed out before this (schema before ka02) may still carry practice frames mixed
in from elsewhere (`mixed_frame_positions`): they are shown, must be labelled exactly once,
and are split out of the submission as before.

Agreement is backend.supervisors.agreement's normalised distance over the components people
correct (HUMAN_COMPONENTS: rotation, extension, turntable), with a tolerance looser than the
supervisors' EPSILON_TILDE: a person dragging a mouse is not a planner, and 25% of a step bound
(3.75°, 2.5 mm RMS, 3.75° of table) is the precision the overlay lets one aim for comfortably.
"""

from __future__ import annotations

import math
import random
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import JSON, Connection, Select, case, func, select
from sqlalchemy.orm import Session

from backend.db.base import UTCDateTime, utcnow
from backend.db.errors import InvalidInput, NotFound
from backend.db.frames import FrameStore
from backend.db.labelling import check_assignment_id
from backend.db.models import (
    Assignment,
    Frame,
    KnownAnswer,
    KnownAnswerResponse,
    Person,
)
from backend.db.schemas import FrameIn, check_control
from backend.db.session import connection_of, statement
from backend.sim import limits
from backend.supervisors.agreement import HUMAN_COMPONENTS, control_distance
from backend.supervisors.tiers import Tier

# Normalised mean squared distance over the corrected components: RMS 25% of the step bound.
AGREEMENT_TOLERANCE: float = 0.25**2
# How many known-answer frames go unannounced into each real assignment.
MIXED_PER_ASSIGNMENT: int = 2
CONTEXTS: tuple[str, ...] = ("tutorial", "assignment")
PURPOSES: tuple[str, ...] = ("practice", "quality")


# --- building the set -------------------------------------------------------------------------


@dataclass(frozen=True)
class GeneratedFrame:
    frame: FrameIn
    expert_control: list[float]
    scene_seed: int


def generate_frames(count: int, *, seed: int = 7) -> list[GeneratedFrame]:
    """`count` frames of seeded simulated scenes, each answered by the simulated expert.

    Each scene is driven some steps by the simulated crowd (so the arm is where a learner would
    take it: mid-approach, often beside clutter), and the frame there is answered by the
    simulated expert planning on a copy of the world. Frames where the expert's answer is mostly
    a turn of the table are skipped: practice is about aiming the arm, which most frames of real
    work ask for (the turntable is judged too, so leaving it still is the right answer here).
    The analytical supervisor's control is the frame's `policy_control` (the starting value a
    person corrects, as with a real, imperfect policy's frames).
    """
    from backend.sim.render import render
    from backend.sim.scenes import sample_scene
    from backend.sim.world import World
    from backend.supervisors.analytical import AnalyticalSupervisor
    from backend.supervisors.base import Observation
    from backend.supervisors.sim_crowd import SimCrowdSupervisor
    from backend.supervisors.sim_expert import SimExpertSupervisor

    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    analytical = AnalyticalSupervisor()
    crowd = SimCrowdSupervisor()
    expert = SimExpertSupervisor(seed=seed)
    out: list[GeneratedFrame] = []
    max_candidates = 8 * count
    for k in range(max_candidates):
        if len(out) == count:
            break
        scene_seed = seed * 1000 + k
        rng = np.random.default_rng(scene_seed)
        world = World(sample_scene(rng, clutter=(2, 5), shapes="train"))
        for _ in range(int(rng.integers(6, 40))):
            world.step(crowd.control(Observation(world.state, render(world), world)))
        frame = render(world)
        state = world.state
        expert.reset()
        answer = limits.clip_control(expert.control(Observation(state, frame, world.copy())))
        if abs(answer[3]) > 0.25 * limits.STEP_BOUNDS[3]:
            continue
        policy = analytical.control(Observation(state, frame))
        out.append(
            GeneratedFrame(
                FrameIn(image=frame, state=state.tolist(), policy_control=policy.tolist()),
                answer.tolist(),
                scene_seed,
            )
        )
    if len(out) < count:
        raise ValueError(
            f"found only {len(out)} of {count} usable known-answer frames in "
            f"{max_candidates} scenes"
        )
    return out


def add_known_answers(
    session: Session, store: FrameStore, generated: Sequence[GeneratedFrame]
) -> list[KnownAnswer]:
    """Store generated known-answer frames as practice frames (frames of no roll-out), numbered
    after those already stored."""
    from backend.db.rollouts import new_frame_rows

    start = session.scalar(
        select(func.coalesce(func.max(Frame.t) + 1, 0)).where(Frame.rollout_id.is_(None))
    )
    frames = [
        Frame(**{**row, "t": start + row["t"]})
        for row in new_frame_rows([g.frame for g in generated], store)
    ]
    session.add_all(frames)
    session.flush()
    answers = [
        KnownAnswer(
            frame_id=frame.id,
            expert_control=g.expert_control,
            source=Tier.sim_expert,
            scene_seed=g.scene_seed,
        )
        for frame, g in zip(frames, generated, strict=True)
    ]
    session.add_all(answers)
    session.flush()
    return answers


def list_known_answers(session: Session) -> list[KnownAnswer]:
    """The practice frames' answers (the tutorial's; quality frames are never listed)."""
    return list(
        session.scalars(
            select(KnownAnswer).where(KnownAnswer.purpose == "practice").order_by(KnownAnswer.id)
        )
    )


def known_answer_frames(session: Session) -> list[tuple[KnownAnswer, Frame]]:
    """The practice frames with their answers."""
    return list(
        session.execute(
            select(KnownAnswer, Frame)
            .join(Frame, Frame.id == KnownAnswer.frame_id)
            .where(KnownAnswer.purpose == "practice")
            .order_by(KnownAnswer.id)
        )
    )


# --- quality frames: a real roll-out's own ----------------------------------------------------


def answer_rollout_frames(
    snapshots: Sequence[dict[str, Any] | None], seed: int, count: int = MIXED_PER_ASSIGNMENT
) -> list[tuple[int, list[float]]]:
    """(t, the simulated expert's answer) for `count` frames of a roll-out, from the worlds
    stored with its frames; run it outside any transaction (the planner takes ~50 ms a frame).

    Frames are picked deterministically from `seed`, never the first (it sets the starting
    correction), preferring frames whose answer is not mostly a turn of the table (as the
    practice frames); frames without a stored world are skipped.
    """
    from backend.sim.render import render
    from backend.sim.world import World
    from backend.supervisors.base import Observation
    from backend.supervisors.sim_expert import SimExpertSupervisor

    candidates = [t for t in range(1, len(snapshots)) if snapshots[t] is not None]
    random.Random(seed).shuffle(candidates)
    expert = SimExpertSupervisor(seed=seed)
    chosen: list[tuple[int, list[float]]] = []
    turns: list[tuple[int, list[float]]] = []
    for t in candidates[: 4 * count]:
        if len(chosen) == count:
            break
        world = World.from_snapshot(snapshots[t])
        expert.reset()
        answer = limits.clip_control(
            expert.control(Observation(world.state, render(world), world.copy()))
        ).tolist()
        if abs(answer[3]) > 0.25 * limits.STEP_BOUNDS[3]:
            turns.append((t, answer))
        else:
            chosen.append((t, answer))
    chosen += turns[: count - len(chosen)]
    return sorted(chosen)


def add_rollout_known_answers(
    session: Session,
    rollout_id: int,
    answers: Sequence[tuple[int, Sequence[float]]],
    scene_seed: int,
) -> list[KnownAnswer]:
    """Store answers (answer_rollout_frames) for frames of a stored roll-out, as quality
    frames. Frames that already have one keep it (a retried job adds nothing)."""
    frames = dict(
        session.execute(
            select(Frame.t, Frame.id).where(
                Frame.rollout_id == rollout_id, Frame.t.in_([t for t, _ in answers])
            )
        ).all()
    )
    taken = set(
        session.scalars(
            select(KnownAnswer.frame_id).where(KnownAnswer.frame_id.in_(frames.values()))
        )
    )
    rows = [
        KnownAnswer(
            frame_id=frames[t],
            expert_control=check_control(list(control)),
            source=Tier.sim_expert,
            scene_seed=int(scene_seed),
            purpose="quality",
        )
        for t, control in answers
        if t in frames and frames[t] not in taken
    ]
    session.add_all(rows)
    session.flush()
    return rows


# --- answering ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Verdict:
    distance: float
    agrees: bool
    expert_control: list[float]
    control: list[float]


def judge(control: Sequence[float], expert_control: Sequence[float]) -> Verdict:
    """How a person's control compares with the expert's (the corrected components only: the
    gripper is the policy's own)."""
    checked = check_control(control)
    distance = control_distance(checked, expert_control, HUMAN_COMPONENTS)
    return Verdict(distance, distance <= AGREEMENT_TOLERANCE, list(expert_control), checked)


def answer_in_tutorial(
    session: Session, known_answer_id: int, person_id: int, control: Sequence[float]
) -> Verdict:
    """Record a practice answer and return the verdict (ValueError for a bad control)."""
    ka = session.get(KnownAnswer, known_answer_id)
    if ka is None or ka.purpose != "practice":  # a quality frame's answer is never shown
        raise NotFound(f"no practice frame {known_answer_id}")
    verdict = judge(control, ka.expert_control)
    now = utcnow()
    session.add(
        KnownAnswerResponse(
            known_answer_id=ka.id,
            person_id=person_id,
            context="tutorial",
            control=verdict.control,
            distance=verdict.distance,
            agrees=verdict.agrees,
            created_at=now,
            answered_at=now,
        )
    )
    session.flush()
    return verdict


def feedback_message(verdict: Verdict) -> str:
    """One plain sentence for the person: what to do differently, component by component."""
    if verdict.agrees:
        return "Agreed with the simulated expert."
    parts = []
    d_rot = verdict.expert_control[0] - verdict.control[0]
    d_ext = verdict.expert_control[1] - verdict.control[1]
    if abs(d_rot) > 0.25 * limits.STEP_BOUNDS[0]:
        # Rotation is counter-clockwise positive and the camera looks down with the base at the
        # bottom of the image, so a larger rotation swings the gripper to the left on screen.
        side = "left" if d_rot > 0 else "right"
        parts.append(f"rotate {abs(math.degrees(d_rot)):.1f}° further to the {side}")
    if abs(d_ext) > 0.25 * limits.STEP_BOUNDS[1]:
        parts.append(f"{'extend' if d_ext > 0 else 'retract'} {abs(d_ext) * 1000:.1f} mm more")
    d_turn = verdict.expert_control[3] - verdict.control[3]
    if abs(d_turn) > 0.25 * limits.STEP_BOUNDS[3]:
        # The turntable angle is counter-clockwise positive, and so it looks on screen.
        way = "counter-clockwise" if d_turn > 0 else "clockwise"
        parts.append(f"turn the table {abs(math.degrees(d_turn)):.1f}° further {way}")
    hint = "; ".join(parts) if parts else "close, but not within the tolerance"
    return f"Not quite: the simulated expert would {hint}."


# --- measuring real work ------------------------------------------------------------------------


def plan_known_answers(session: Session, assignment: Assignment) -> list[KnownAnswerResponse]:
    """The quality frames of a new assignment's roll-out, recorded as this person's pending
    responses (call in the claim's write transaction; calling again changes nothing)."""
    query = select(KnownAnswerResponse).where(KnownAnswerResponse.assignment_id == assignment.id)
    existing = list(session.scalars(query))
    if existing:
        return existing
    mix_into_new_assignment(session, assignment)
    return list(session.scalars(query.order_by(KnownAnswerResponse.position)))


_QUALITY_FRAMES_OF = statement(
    "SELECT k.id, f.t FROM known_answers k JOIN frames f ON f.id = k.frame_id"
    " WHERE f.rollout_id = :rollout_id AND k.purpose = 'quality' ORDER BY f.t",
    columns="id t",
)
_INSERT_PENDING = statement(
    "INSERT INTO known_answer_responses (known_answer_id, person_id, assignment_id, context,"
    " position, created_at) VALUES (:known_answer_id, :person_id, :assignment_id, 'assignment',"
    " :position, :created_at)",
    created_at=UTCDateTime(),
)


def mix_into_new_assignment(session: Session | Connection, assignment: Assignment) -> None:
    """plan_known_answers for an assignment just claimed, in Core statements for the hot path
    of handing out work. Its roll-out's own quality frames become pending responses; no frame is
    added to what the person sees (only assignments from before ka02 show frames from
    elsewhere)."""
    connection = connection_of(session)
    rows = connection.execute(_QUALITY_FRAMES_OF, {"rollout_id": assignment.rollout_id}).all()
    if rows:
        now = utcnow()
        connection.execute(
            _INSERT_PENDING,
            [
                {
                    "known_answer_id": ka_id,
                    "person_id": assignment.person_id,
                    "assignment_id": assignment.id,
                    "position": t,
                    "created_at": now,
                }
                for ka_id, t in rows
            ],
        )


_MIXED_FRAME_POSITIONS = statement(
    "SELECT r.position, k.frame_id FROM known_answer_responses r"
    " JOIN known_answers k ON k.id = r.known_answer_id"
    " JOIN frames f ON f.id = k.frame_id JOIN assignments a ON a.id = r.assignment_id"
    " WHERE r.assignment_id = :assignment_id"
    " AND (f.rollout_id IS NULL OR f.rollout_id != a.rollout_id) ORDER BY r.position",
    columns="position frame_id",
)


def mixed_frame_positions(
    session: Session | Connection, assignment_id: str
) -> list[tuple[int, int]]:
    """Frames from elsewhere mixed into an assignment handed out before ka02, as (position in
    the mixed list, frame id) in position order; the assignment is shown with them as it was
    first handed out. Empty for every assignment handed out since (its quality frames are its
    roll-out's own)."""
    rows = connection_of(session).execute(
        _MIXED_FRAME_POSITIONS, {"assignment_id": str(assignment_id)}
    )
    return [(int(position), int(frame_id)) for position, frame_id in rows]


def insert_mixed(items: list[Any], mixed: Sequence[tuple[int, Any]]) -> list[Any]:
    """`items` with each (position, item) of `mixed` inserted at its position, in order."""
    out = list(items)
    for position, item in mixed:
        out.insert(min(max(position, 0), len(out)), item)
    return out


_PENDING_ANSWERS = statement(
    "SELECT r.id, k.frame_id, k.expert_control, r.control IS NOT NULL,"
    " (f.rollout_id IS NULL OR f.rollout_id != a.rollout_id)"
    " FROM known_answer_responses r JOIN known_answers k ON k.id = r.known_answer_id"
    " JOIN frames f ON f.id = k.frame_id JOIN assignments a ON a.id = r.assignment_id"
    " WHERE r.assignment_id = :assignment_id AND r.person_id = :person_id",
    columns="id frame_id expert_control answered foreign",
    types={"expert_control": JSON},
)
_RECORD_ANSWER = statement(
    "UPDATE known_answer_responses SET control = :control, distance = :distance,"
    " agrees = :agrees, answered_at = :answered_at WHERE id = :id",
    control=JSON(),
    answered_at=UTCDateTime(),
)


def take_known_answer_labels(
    session: Session | Connection,
    assignment_id: str,
    person_id: int,
    labels: Sequence[tuple[int, Sequence[float]]],
    unsure: Collection[int] = (),
) -> list[tuple[int, Sequence[float]]]:
    """Record the answers to this assignment's known-answer frames; return the labels to store
    and charge (the normal submission). A frame in `unsure` ("I can't tell") is not judged: it
    stays unanswered, as a frame not shown would.

    A quality frame of the roll-out itself stays among the labels (it is a frame of the roll-out
    like any other). A frame mixed in from elsewhere (assignments from before ka02) is split
    out, and must be labelled exactly once: InvalidInput (422) if it is missing or repeated.
    Runs in the submission's transaction, so a refused submission records nothing; a repeated
    submission keeps the first answers. One query when the assignment has none.
    """
    check_assignment_id(assignment_id)  # before the first query: a NUL byte was a 500 on PostgreSQL
    connection = connection_of(session)
    pending = {
        frame_id: (response_id, expert, answered, foreign)
        for response_id, frame_id, expert, answered, foreign in connection.execute(
            _PENDING_ANSWERS, {"assignment_id": str(assignment_id), "person_id": person_id}
        )
    }
    if not pending:
        return list(labels)
    real: list[tuple[int, Sequence[float]]] = []
    answers = []
    seen: dict[int, int] = {}
    errors: list[dict] = []
    now = utcnow()
    for i, (frame_id, control) in enumerate(labels):
        hit = pending.get(int(frame_id)) if isinstance(frame_id, int | np.integer) else None
        if hit is None:
            real.append((frame_id, control))
            continue
        response_id, expert, answered, foreign = hit
        if not foreign:
            real.append((frame_id, control))  # the roll-out's own: stored and checked as such
        elif int(frame_id) in seen:
            errors.append(
                {"loc": ["labels", i, "frame_id"], "msg": f"frame {frame_id} is labelled twice"}
            )
        seen[int(frame_id)] = i
        if int(frame_id) in unsure:
            continue
        if answered or int(frame_id) in {a["frame_id"] for a in answers}:
            continue  # answered by an earlier (identical) submission, or above
        try:
            verdict = judge(control, expert)
        except ValueError as exc:
            if foreign:  # not stored as a label, so no later check would name the problem
                errors.append({"loc": ["labels", i, "control"], "msg": str(exc)})
            continue  # an own frame's control is checked with the others
        answers.append(
            {
                "control": list(verdict.control),
                "distance": float(verdict.distance),
                "agrees": bool(verdict.agrees),
                "answered_at": now,
                "id": response_id,
                "frame_id": int(frame_id),
            }
        )
    missing = sorted(f for f, hit in pending.items() if hit[3] and f not in seen)
    if missing:
        errors.append(
            {
                "loc": ["labels"],
                "msg": f"one label per frame is needed; {len(missing)} missing: "
                + ", ".join(map(str, missing)),
            }
        )
    if errors:
        raise InvalidInput(errors)
    if answers:
        connection.execute(_RECORD_ANSWER, answers)
    return real


# --- quality scores -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Quality:
    username: str
    role: str
    answered: int  # known-answer frames answered inside real work
    agreed: int
    quality: float | None  # agreed / answered; None before any
    mean_distance: float | None
    practice_answered: int
    practice_agreed: int


def _tallies(*by: Any) -> Select:
    """(*by, answered, agreed, mean distance) of the known-answer frames answered with a
    control (not "can't tell"), grouped by `by`."""
    return (
        select(
            *by,
            func.count(),
            # CASE, not CAST: PostgreSQL cannot cast boolean to a float.
            func.sum(case((KnownAnswerResponse.agrees, 1), else_=0)),
            func.avg(KnownAnswerResponse.distance),
        )
        .join(Person, Person.id == KnownAnswerResponse.person_id)
        .where(KnownAnswerResponse.control.is_not(None))
        .group_by(*by)
    )


def answers_by_person(session: Session) -> dict[int, list[dict[str, Any]]]:
    """Per known answer (by id): each person's answers to it in each context, by username."""
    rows = session.execute(
        _tallies(
            KnownAnswerResponse.known_answer_id, Person.username, KnownAnswerResponse.context
        ).order_by(Person.username)
    )
    by_answer: dict[int, list[dict[str, Any]]] = {}
    for answer_id, username, context, n, agreed, mean_d in rows:
        by_answer.setdefault(answer_id, []).append(
            {
                "username": username,
                "context": context,
                "answered": int(n),
                "agreed": int(agreed or 0),
                "mean_distance": None if mean_d is None else float(mean_d),
            }
        )
    return by_answer


def quality_scores(session: Session) -> dict[str, Quality]:
    """Each labeller's agreement with the known answers, by username."""
    rows = session.execute(_tallies(Person.username, Person.role, KnownAnswerResponse.context))
    acc: dict[str, dict[str, Any]] = {}
    for username, role, context, n, agreed, mean_d in rows:
        entry = acc.setdefault(username, {"role": role})
        entry[context] = (int(n), int(round(agreed or 0)), mean_d)
    out = {}
    for username, entry in acc.items():
        n, agreed, mean_d = entry.get("assignment", (0, 0, None))
        pn, pagreed, _ = entry.get("tutorial", (0, 0, None))
        out[username] = Quality(
            username,
            entry["role"],
            n,
            agreed,
            agreed / n if n else None,
            float(mean_d) if mean_d is not None else None,
            pn,
            pagreed,
        )
    return out
