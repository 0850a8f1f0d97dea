"""Known-answer frames: judging an answer, a roll-out's own quality frames measuring the person
who labels it, practice frames kept apart, and the quality scores (SQLite and PostgreSQL)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pages_support import build_known_answers, person, queued_rollout
from sqlalchemy import select

from backend.api.routers.dashboard import build_overview
from backend.db import known_answers as ka
from backend.db.errors import InvalidInput
from backend.db.labelling import claim_assignment, submit_labels
from backend.db.models import Frame, Label
from backend.sim import limits


def test_an_answer_agrees_within_the_tolerance_on_the_corrected_components_only():
    expert = [0.1, 0.005, 0.0, 0.2]
    assert ka.judge([0.1, 0.005, -0.005, 0.2], expert).agrees  # the gripper is ignored
    near = ka.judge([0.1 + 0.2 * limits.STEP_BOUNDS[0], 0.005, 0, 0.2], expert)
    assert near.agrees and near.distance == pytest.approx(0.2**2 / 3)
    far = ka.judge([-0.1, -0.005, 0, -0.2], expert)
    assert not far.agrees
    message = ka.feedback_message(far)
    assert f"rotate {math.degrees(0.2):.1f}° further to the left" in message
    assert "extend 10.0 mm more" in message
    assert f"turn the table {math.degrees(0.4):.1f}° further counter-clockwise" in message
    assert not ka.judge([0.1, 0.005, 0.0, -0.2], expert).agrees  # the turntable counts
    with pytest.raises(ValueError, match="rotation"):
        ka.judge([1.0, 0, 0, 0], expert)


def test_a_rollouts_own_quality_frames_measure_the_person_labelling_it(db, store):
    build_known_answers(db, store)  # practice frames: never planned into real work
    worker = person(db, "worker", "crowd")
    run_id = queued_rollout(db, store, n=6)
    expert = {2: [0.1, 0.005, 0.0, 0.0], 4: [-0.1, -0.005, 0.0, 0.0]}
    with db.session(write=False) as s:
        (rollout_id,) = s.scalars(select(Frame.rollout_id).distinct().where(Frame.t == 5))
    with db.session() as s:
        made = ka.add_rollout_known_answers(s, rollout_id, sorted(expert.items()), 0)
        assert ka.add_rollout_known_answers(s, rollout_id, sorted(expert.items()), 0) == []
    with db.session() as s:
        assignment = claim_assignment(s, worker, "crowd", 600.0)
        planned = ka.plan_known_answers(s, assignment)
        again = ka.plan_known_answers(s, assignment)
        assignment_id = assignment.id
    assert {r.known_answer_id for r in planned} == {k.id for k in made}
    assert {r.id for r in planned} == {r.id for r in again}  # asking again changes nothing
    assert [r.position for r in planned] == [2, 4]
    with db.session(write=False) as s:
        assert ka.mixed_frame_positions(s, assignment_id) == []  # nothing shown from elsewhere
        real = list(
            s.scalars(select(Frame).where(Frame.rollout_id == rollout_id).order_by(Frame.t))
        )
    labels = [(f.id, [0.0, 0.005, 0.0, 0.0]) for f in real]
    labels[2] = (real[2].id, expert[2])
    labels[4] = (real[4].id, [0.2, 0.01, 0.0, 0.0])
    # A submission refused by the normal checks records no answers either (one transaction).
    with pytest.raises(InvalidInput), db.session() as s:
        rest = ka.take_known_answer_labels(s, assignment_id, worker, labels[1:])
        submit_labels(s, assignment_id, worker, rest)
    with db.session(write=False) as s:
        assert ka.quality_scores(s) == {}
    with db.session() as s:
        rest = ka.take_known_answer_labels(s, assignment_id, worker, labels)
        submission = submit_labels(s, assignment_id, worker, rest)
    assert submission.labels == 6 and len(rest) == 6  # the quality frames are labels too
    with db.session(write=False) as s:
        stored = s.scalars(select(Label.frame_id).where(Label.run_id == run_id)).all()
        quality = ka.quality_scores(s)["worker"]
    assert sorted(stored) == sorted(f.id for f in real)
    assert (quality.answered, quality.agreed, quality.quality) == (2, 1, 0.5)
    # The dashboard shows it (and its queries run on this backend).
    with db.session(write=False) as s:
        overview = build_overview(s)
    (row,) = [p for p in overview.people if p.username == "worker"]
    assert (row.known_answers, row.agreed, row.quality, row.labels) == (2, 1, 0.5, 6)
    assert [r.id for r in overview.runs] == [run_id]  # the known-answer holder is not a run
    # The same body again: the first answers stand, nothing is added.
    with db.session() as s:
        rest = ka.take_known_answer_labels(s, assignment_id, worker, labels)
        assert not submit_labels(s, assignment_id, worker, rest).created
    with db.session(write=False) as s:
        assert ka.quality_scores(s)["worker"].answered == 2


def test_practice_frames_are_never_planned_into_real_work(db, store):
    build_known_answers(db, store, n=4)
    worker = person(db, "worker", "crowd")
    queued_rollout(db, store, n=4)
    with db.session() as s:
        a = claim_assignment(s, worker, "crowd", 600.0)
        assert ka.plan_known_answers(s, a) == []


def test_practice_answers_count_apart_from_real_work(db, store):
    answers = build_known_answers(db, store, n=2)
    worker = person(db, "worker", "expert")
    with db.session() as s:
        verdict = ka.answer_in_tutorial(s, answers[0].id, worker, answers[0].expert_control)
        ka.answer_in_tutorial(s, answers[1].id, worker, [0.0, -0.01, 0.0, 0.0])
    assert verdict.agrees and verdict.distance == 0
    with db.session(write=False) as s:
        q = ka.quality_scores(s)["worker"]
    assert (q.practice_answered, q.practice_agreed, q.answered, q.quality) == (2, 1, 0, None)


def test_the_simulated_expert_answers_frames_of_real_scenes():
    generated = ka.generate_frames(1, seed=3)
    (g,) = generated
    assert g.frame.image.shape == (limits.IMAGE_SIZE, limits.IMAGE_SIZE, 3)
    assert np.all(np.abs(g.expert_control) <= limits.STEP_BOUNDS + 1e-12)
    assert abs(g.expert_control[3]) <= 0.25 * limits.STEP_BOUNDS[3]  # not a table turn
    assert ka.generate_frames(1, seed=3)[0].expert_control == g.expert_control  # deterministic
    with pytest.raises(ValueError, match="count"):
        ka.generate_frames(0)
