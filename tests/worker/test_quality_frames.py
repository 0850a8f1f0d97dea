"""The worker answers a few frames of every roll-out it queues for people (issue 12, item 1):
the simulated expert, from each frame's stored world, so those frames measure quality unseen."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from backend.db import known_answers as ka
from backend.db.models import Frame, LabelTask
from backend.db.runs import get_run

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)  # the same code on PostgreSQL
def test_rollouts_queued_for_people_carry_their_own_quality_frames(db, make_worker, make_run):
    run_id = make_run(tiers=[{"tier": "crowd", "demos": 2}])
    make_worker().run(idle_exit_seconds=1.0)
    with db.session(write=False) as session:
        assert get_run(session, run_id).status == "waiting_for_labels"
        tasks = list(session.scalars(select(LabelTask).where(LabelTask.run_id == run_id)))
        assert len(tasks) == 2
        for task in tasks:
            rows = session.execute(
                select(ka.KnownAnswer, Frame)
                .join(Frame, Frame.id == ka.KnownAnswer.frame_id)
                .where(Frame.rollout_id == task.rollout_id)
            ).all()
            assert len(rows) == ka.MIXED_PER_ASSIGNMENT
            for answer, frame in rows:
                assert answer.purpose == "quality" and answer.source == "sim_expert"
                assert frame.t > 0 and frame.world_snapshot is not None
        assert ka.list_known_answers(session) == []  # none of them is a practice frame
