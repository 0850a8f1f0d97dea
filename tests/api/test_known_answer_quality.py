"""Known answers that cannot be gamed (issue 12, item 1): practice frames and the frames that
measure quality are disjoint; the quality frames are a roll-out's own (nothing in the assignment
tells them apart: ids, t, scene, worlds); every frame is labelled exactly once, or 422."""

from __future__ import annotations

import numpy as np
import pytest
from api_support import World, labels_body, rendered_frames
from sqlalchemy import func, select

from backend.db import known_answers as ka
from backend.db.models import Label
from backend.sim import limits

EXPERT_AT = {3: [0.1, 0.005, 0.0, 0.0], 7: [-0.05, -0.002, 0.0, 0.1]}
WRONG = [0.2, -0.01, 0.0, -0.2]


def _setup(world: World, n: int = 10) -> tuple[int, list[int], dict[int, int]]:
    """Practice frames, and a queued crowd roll-out with quality frames at t = 3 and 7.
    (rollout id, its frame ids, known-answer id by t)."""
    practice = [
        ka.GeneratedFrame(f, [0.05, 0.005, 0.0, 0.0], k)
        for k, f in enumerate(rendered_frames(9, 3))
    ]
    with world.db.session() as session:
        ka.add_known_answers(session, world.store, practice)
    run_id = world.run()
    rollout_id, frame_ids = world.rollout(run_id, "crowd", n=n)
    with world.db.session() as session:
        made = ka.add_rollout_known_answers(session, rollout_id, sorted(EXPERT_AT.items()), 0)
    by_t = {3: made[0].id, 7: made[1].id}
    return rollout_id, frame_ids, by_t


def _take(world: World, headers) -> dict:
    r = world.client.post("/api/v1/assignments", headers=headers)
    assert r.status_code == 201, r.text
    return r.json()


def _body(frame_ids: list[int]) -> dict:
    body = labels_body(frame_ids, [0.0, 0.0, 0.0, 0.0])
    for t, control in EXPERT_AT.items():
        body["labels"][t]["control"] = control if t == 3 else WRONG
    return body


def _labels(world: World) -> int:
    with world.db.session(write=False) as session:
        return session.scalar(select(func.count()).select_from(Label))


def test_practice_frames_never_show_up_in_real_work_and_quality_answers_are_never_shown(
    world: World,
):
    rollout_id, frame_ids, by_t = _setup(world)
    crowd = world.user("crowd")
    practice = world.client.get("/api/v1/tutorial/practice", headers=crowd).json()["items"]
    practice_ids = {item["frame_id"] for item in practice}
    assert len(practice) == 3 and not practice_ids & set(frame_ids)
    a = _take(world, crowd)
    assert not practice_ids & {f["frame_id"] for f in a["frames"]}
    for known_answer_id in by_t.values():  # a quality frame's answer is not to be had
        r = world.client.post(
            f"/api/v1/tutorial/practice/{known_answer_id}/answer",
            json={"control": [0, 0, 0, 0]},
            headers=crowd,
        )
        assert r.status_code == 404, r.text


def test_an_assignment_is_its_rollout_and_nothing_else(world: World):
    rollout_id, frame_ids, _ = _setup(world)
    crowd = world.user("crowd")
    a = _take(world, crowd)
    assert a["rollout_id"] == rollout_id
    assert [f["frame_id"] for f in a["frames"]] == frame_ids
    assert [f["t"] for f in a["frames"]] == list(range(len(frame_ids)))
    again = world.client.get(f"/api/v1/assignments/{a['assignment_id']}", headers=crowd).json()
    assert again["frames"] == a["frames"]
    worlds = world.client.get(f"/api/v1/assignments/{a['assignment_id']}/worlds", headers=crowd)
    assert [f["frame_id"] for f in worlds.json()["frames"]] == frame_ids


def test_quality_frames_are_labelled_paid_and_scored_like_the_others(world: World):
    rollout_id, frame_ids, _ = _setup(world)
    crowd = world.user("crowd", "quinn")
    a = _take(world, crowd)
    r = world.client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels", json=_body(frame_ids), headers=crowd
    )
    assert r.status_code == 201, r.text
    assert r.json()["labels"] == len(frame_ids) == _labels(world)
    with world.db.session(write=False) as session:
        quality = ka.quality_scores(session)["quinn"]
    assert (quality.answered, quality.agreed, quality.quality) == (2, 1, 0.5)
    # The same body again: 200, the first answers stand.
    again = world.client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels", json=_body(frame_ids), headers=crowd
    )
    assert again.status_code == 200
    with world.db.session(write=False) as session:
        assert ka.quality_scores(session)["quinn"].answered == 2


@pytest.mark.parametrize("fault", ["omitted", "twice"])
def test_omitting_or_repeating_a_quality_frame_is_422_and_records_nothing(world: World, fault):
    rollout_id, frame_ids, _ = _setup(world)
    crowd = world.user("crowd", "rita")
    a = _take(world, crowd)
    body = _body(frame_ids)
    if fault == "omitted":
        del body["labels"][3]
    else:
        body["labels"].append(dict(body["labels"][3]))
    r = world.client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels", json=body, headers=crowd
    )
    assert r.status_code == 422, r.text
    assert _labels(world) == 0
    with world.db.session(write=False) as session:
        assert "rita" not in ka.quality_scores(session)


@pytest.mark.parametrize("fault", ["omitted", "twice", None])
def test_a_frame_mixed_in_before_the_upgrade_is_labelled_exactly_once(world: World, fault):
    """Assignments handed out before ka02 carry a practice frame from elsewhere."""
    _, frame_ids, _ = _setup(world)
    crowd = world.user("crowd", "sam")
    a = _take(world, crowd)
    person_id = _person_id(world, "sam")
    with world.db.session() as session:
        (practice, frame), *_ = ka.known_answer_frames(session)
        session.add(
            ka.KnownAnswerResponse(
                known_answer_id=practice.id,
                person_id=person_id,
                assignment_id=a["assignment_id"],
                context="assignment",
                position=5,
            )
        )
        foreign_id = frame.id
    shown = world.client.get(f"/api/v1/assignments/{a['assignment_id']}", headers=crowd).json()
    assert [f["frame_id"] for f in shown["frames"]][5] == foreign_id
    body = _body(frame_ids)
    if fault != "omitted":
        body["labels"].append({"frame_id": foreign_id, "control": practice.expert_control})
    if fault == "twice":
        body["labels"].append({"frame_id": foreign_id, "control": practice.expert_control})
    r = world.client.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels", json=body, headers=crowd
    )
    if fault is not None:
        assert r.status_code == 422, r.text
        assert _labels(world) == 0
        return
    assert r.status_code == 201, r.text
    assert r.json()["labels"] == len(frame_ids) == _labels(world)  # not stored as a label
    with world.db.session(write=False) as session:
        assert ka.quality_scores(session)["sam"].answered == 3


def test_practice_frames_belong_to_no_run_and_are_served_as_frames(world: World):
    from backend.db.models import Frame, Rollout, Run

    with world.db.session() as session:
        first = ka.add_known_answers(session, world.store, _practice(2))
        more = ka.add_known_answers(session, world.store, _practice(1))  # numbered after them
    with world.db.session(write=False) as session:
        assert session.scalar(select(func.count()).select_from(Run)) == 0
        assert session.scalar(select(func.count()).select_from(Rollout)) == 0
        frames = session.scalars(select(Frame).order_by(Frame.id)).all()
        assert [(f.rollout_id, f.t) for f in frames] == [(None, 0), (None, 1), (None, 2)]
        assert [a.frame_id for a in first + more] == [f.id for f in frames]
    crowd = world.user("crowd")
    assert world.client.get("/api/v1/runs", headers=crowd).json() == []
    items = world.client.get("/api/v1/tutorial/practice", headers=crowd).json()["items"]
    assert [i["frame_id"] for i in items] == [f.id for f in frames]
    for item in items:
        assert item["image_url"] == f"/api/v1/frames/{item['frame_id']}.png"
        png = world.client.get(item["image_url"], headers=crowd)
        assert png.status_code == 200 and png.content.startswith(b"\x89PNG")


def _practice(n: int) -> list[ka.GeneratedFrame]:
    return [
        ka.GeneratedFrame(f, [0.05, 0.005, 0.0, 0.0], k)
        for k, f in enumerate(rendered_frames(5, n))
    ]


def _person_id(world: World, username: str) -> int:
    from backend.db.people import get_person_by_username

    with world.db.session(write=False) as session:
        return get_person_by_username(session, username).id


def test_the_simulated_expert_answers_a_rollouts_own_frames_from_their_worlds():
    from backend.sim.render import render
    from backend.sim.scenes import sample_scene
    from backend.sim.world import World as SimWorld

    world = SimWorld(sample_scene(np.random.default_rng(4), clutter=(1, 8), shapes="train"))
    snapshots = []
    for _ in range(12):
        snapshots.append(world.snapshot())
        render(world)
        world.step(np.array([0.05, 0.005, 0.0, 0.0]))
    answers = ka.answer_rollout_frames(snapshots, seed=11)
    assert len(answers) == ka.MIXED_PER_ASSIGNMENT
    ts = [t for t, _ in answers]
    assert ts == sorted(set(ts)) and 0 not in ts
    for _, control in answers:
        assert np.all(np.abs(control) <= np.asarray(limits.STEP_BOUNDS) + 1e-12)
    assert ka.answer_rollout_frames(snapshots, seed=11) == answers  # deterministic
    assert ka.answer_rollout_frames([None] * 5, seed=1) == []  # no worlds, no answers


def test_a_quality_frame_keeps_its_rollouts_unsigned_seed(world: World):
    # A roll-out's seed is unsigned 32-bit; on PostgreSQL an INTEGER column refused the upper
    # half ("integer out of range") and the worker's roll-out job died with it.
    from backend.sim.seeds import MAX_SEED

    run_id = world.run()
    rollout_id, _ = world.rollout(run_id, "crowd", n=4)
    with world.db.session() as session:
        made = ka.add_rollout_known_answers(session, rollout_id, [(1, [0.0] * 4)], MAX_SEED)
        answer_id = made[0].id
    with world.db.session(write=False) as session:
        assert session.get(ka.KnownAnswer, answer_id).scene_seed == MAX_SEED
