"""Roll-outs and their frames, and the queue of roll-outs waiting for a human tier's labels."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import orjson
from sqlalchemy import Connection, func, insert, select
from sqlalchemy.orm import Session

from backend.db.errors import Conflict, NotFound
from backend.db.frame_routes import SENT_TO_TIER
from backend.db.frames import FrameStore
from backend.db.models import Frame, LabelTask, Rollout, RolloutStatus, TaskStatus
from backend.db.runs import get_run
from backend.db.schemas import FrameIn, check_vector4
from backend.db.session import connection_of, statement
from backend.sim.limits import T, denormalise_action
from backend.sim.outcome import Outcome
from backend.supervisors.tiers import HUMAN_TIERS, validate_tier


def create_rollout(
    session: Session,
    run_id: int,
    round: int,
    policy_version: int | None,
    frames: Sequence[FrameIn],
    store: FrameStore,
    *,
    tier: str | None = None,
    seed: int | None = None,
    config: dict[str, Any] | None = None,
    outcome: int | None = None,
) -> Rollout:
    """Store one roll-out: its frames' PNGs in the content-addressed store, their rows in SQL.

    `tier` is the tier whose round this is (default: the run's current tier). Frames are numbered
    t = 0, 1, ... in the order given. PNG files written for a transaction that then rolls back
    are harmless: the store is content-addressed, so they are simply reused or unreferenced.
    """
    run = get_run(session, run_id)
    tier = validate_tier(tier) if tier is not None else run.current_tier
    if round < 0:
        raise ValueError(f"round must be >= 0, got {round}")
    if not frames:
        raise ValueError("a roll-out needs at least one frame")
    if outcome is not None and outcome not in tuple(Outcome):
        raise ValueError(f"outcome is 0, 1 or 2, got {outcome!r}")
    rows = new_frame_rows(frames, store)
    rollout = Rollout(
        run_id=run.id,
        round=round,
        tier=tier,
        policy_version=policy_version,
        seed=seed,
        config=config,
        outcome=outcome,
        status=RolloutStatus.recorded,
    )
    session.add(rollout)
    session.flush()
    session.execute(insert(Frame), [{"rollout_id": rollout.id, **row} for row in rows])
    return rollout


def new_frame_rows(frames: Sequence[FrameIn], store: FrameStore) -> list[dict[str, Any]]:
    """The frames table's rows for `frames` (t = 0, 1, ... in the order given), less their
    rollout_id; their PNGs are written to the store."""
    return [
        {
            "t": t,
            "image_key": store.put_image(frame.image),
            "state": check_vector4(frame.state, f"frame {t} state"),
            "policy_control": check_vector4(frame.policy_control, f"frame {t} policy_control"),
            "world_snapshot": frame.world_snapshot,
        }
        for t, frame in enumerate(frames)
    ]


def random_frames(n: int = T, seed: int = 0) -> list[FrameIn]:
    """A real roll-out's first n frames from the simulator, driven by random actions (seeded): the
    frames that tests and benchmarks store when any real roll-out will do."""
    import numpy as np

    from backend.sim.env import GraspInClutterEnv

    env = GraspInClutterEnv()
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n):
        action = rng.uniform(-1, 1, 4).astype(np.float32)
        control = denormalise_action(action).tolist()
        frames.append(FrameIn(obs["image"].copy(), obs["state"].tolist(), control))
        obs, *_ = env.step(action)
    env.close()
    return frames


def analytical_frames(
    n: int, seed: int, *, clutter: tuple[int, int] = (2, 4), worlds: bool = False
) -> list[FrameIn]:
    """n frames of a real simulated episode (a seeded scene of training shapes with `clutter`
    objects) driven by the analytical supervisor, a stand-in for a policy: images, states and the
    driving control as policy_control; with `worlds`, each frame's world snapshot too (as the
    worker stores them, so the simulated expert can answer frames)."""
    import numpy as np

    from backend.sim.render import render
    from backend.sim.scenes import sample_scene
    from backend.sim.world import World
    from backend.supervisors.analytical import AnalyticalSupervisor
    from backend.supervisors.base import Observation

    world = World(sample_scene(np.random.default_rng(seed), clutter=clutter, shapes="train"))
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


def get_rollout(session: Session, rollout_id: int) -> Rollout:
    rollout = session.get(Rollout, rollout_id)
    if rollout is None:
        raise NotFound(f"no roll-out {rollout_id}")
    return rollout


def frames_of(session: Session, rollout_id: int) -> list[Frame]:
    """A roll-out's frames in time order."""
    return list(
        session.scalars(select(Frame).where(Frame.rollout_id == rollout_id).order_by(Frame.t))
    )


# A frame as the labelling endpoints show it: (id, t, state, policy_control).
FrameRow = tuple[int, int, list[float], list[float]]

# The JSON columns read as text and decoded in one orjson call per request (SQLAlchemy's JSON
# type decodes each value on its own, about 3 us each: 200 per roll-out).
_FRAME_COLUMNS = "SELECT id, t, CAST(state AS TEXT), CAST(policy_control AS TEXT) FROM frames"
_FRAMES_BY_ID = statement(
    f"{_FRAME_COLUMNS} WHERE id IN :ids", columns="id t state policy_control", expanding="ids"
)


def _decoded(rows: Sequence[Any]) -> list[FrameRow]:
    if not rows:
        return []
    vectors = orjson.loads("[" + ",".join(f"{r[2]},{r[3]}" for r in rows) + "]")
    return [(r[0], r[1], vectors[2 * i], vectors[2 * i + 1]) for i, r in enumerate(rows)]


_FRAMES_FOR_TIER = statement(
    "SELECT f.id, f.t, CAST(f.state AS TEXT), CAST(f.policy_control AS TEXT),"
    f" {SENT_TO_TIER} AS mine FROM frames f LEFT JOIN frame_routes r ON r.frame_id = f.id"
    " WHERE f.rollout_id = :rollout_id ORDER BY f.t",
    columns="id t state policy_control mine",
)


def assignment_frames(
    session: Session | Connection, rollout_id: int, tier: str
) -> tuple[list[FrameRow], list[tuple[FrameRow, bool]] | None]:
    """(the frames a tier's assignment of this roll-out labels, in time order; the whole
    roll-out with whether each frame is to be labelled, where that is not every frame, else
    None). In one query: the frames of a roll-out routed per state (frame_routes) are those
    sent to the tier; the rest are there to be seen around them."""
    rows = connection_of(session).execute(
        _FRAMES_FOR_TIER, {"rollout_id": rollout_id, "tier": tier}
    )
    rows = rows.all()
    decoded = _decoded(rows)
    mine = [bool(r[4]) for r in rows]
    frames = [f for f, m in zip(decoded, mine, strict=True) if m]
    if len(frames) == len(decoded):
        return frames, None
    return frames, list(zip(decoded, mine, strict=True))


def frame_rows_by_id(
    session: Session | Connection, frame_ids: Sequence[int]
) -> dict[int, FrameRow]:
    """frame id -> its row, for any frames (known-answer frames mixed into an assignment)."""
    if not frame_ids:
        return {}
    ids = [int(f) for f in frame_ids]
    rows = connection_of(session).execute(_FRAMES_BY_ID, {"ids": ids}).all()
    return {row[0]: row for row in _decoded(rows)}


def get_frame(session: Session, frame_id: int) -> Frame:
    frame = session.get(Frame, frame_id)
    if frame is None:
        raise NotFound(f"no frame {frame_id}")
    return frame


def queue_for_labelling(session: Session, rollout_id: int, tier: str) -> LabelTask:
    """Put a roll-out in the queue of a human tier (crowd, expert): people lease it from there.

    Refused (Conflict) once the run's cap of demonstrations for that tier is used up by queued or
    done roll-outs. Queueing the same roll-out for the same tier again returns the existing task.
    """
    if tier not in HUMAN_TIERS:
        raise ValueError(
            f"only human tiers ({', '.join(HUMAN_TIERS)}) are queued; "
            f"label {str(tier)!r} with record_programmatic_labels"
        )
    rollout = get_rollout(session, rollout_id)
    run = get_run(session, rollout.run_id)
    cap = int(run.tier_settings(tier)["demos"])
    existing = session.scalars(
        select(LabelTask).where(LabelTask.rollout_id == rollout_id, LabelTask.tier == tier)
    ).first()
    if existing is not None:
        return existing
    queued = session.scalar(
        select(func.count()).where(LabelTask.run_id == run.id, LabelTask.tier == tier)
    )
    if queued >= cap:
        raise Conflict(f"run {run.id} has used its cap of {cap} {tier} demonstrations")
    task = LabelTask(run_id=run.id, rollout_id=rollout_id, tier=tier, status=TaskStatus.open)
    session.add(task)
    session.flush()
    return task


def open_tasks(session: Session, run_id: int, tier: str | None = None) -> list[LabelTask]:
    """The run's roll-outs still waiting for human labels (leased or not)."""
    query = select(LabelTask).where(LabelTask.run_id == run_id, LabelTask.status == TaskStatus.open)
    if tier is not None:
        query = query.where(LabelTask.tier == tier)
    return list(session.scalars(query.order_by(LabelTask.id)))
