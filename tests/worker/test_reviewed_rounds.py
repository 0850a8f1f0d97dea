"""A people's round after review, through the real handlers (issue 13, build 4): labels rejected
in review and frames "I can't tell" are left out of training and of the dataset exports, the
ledger and the labels stay as they were (append-only), and a round whose every label was
rejected does not crash the worker: the policy is not retrained, the run says why and goes on."""

from __future__ import annotations

import re

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from backend.api.app import create_app
from backend.db.datasets import DatasetQuery
from backend.db.labelling import submit_labels, take_assignment
from backend.db.models import CostEntry, Label, LabelTask, PolicyVersion
from backend.db.online import get_run_loop
from backend.db.people import create_person
from backend.db.reviews import review_label
from backend.db.rollouts import frames_of
from backend.db.runs import get_run
from backend.sim.limits import T
from worker.runstate import load_dataset

pytestmark = pytest.mark.slow

PASSWORD = "a long enough password"


def ledger(db, run_id: int) -> list[tuple]:
    with db.session(write=False) as session:
        rows = session.scalars(
            select(CostEntry).where(CostEntry.run_id == run_id).order_by(CostEntry.id)
        )
        return [(e.id, e.tier, e.person_id, e.labels, e.demos, e.amount, e.reason) for e in rows]


def label_count(db, run_id: int) -> int:
    with db.session(write=False) as session:
        return session.scalar(select(func.count()).select_from(Label).where(Label.run_id == run_id))


def submit_the_rollout_in_hand(db, person_id: int, unsure_steps=()) -> tuple[int, dict[int, int]]:
    """The person takes the waiting roll-out and labels every frame (the policy's own action),
    with "I can't tell" on `unsure_steps`; (roll-out id, frame id by step)."""
    with db.session() as session:
        assignment, _ = take_assignment(session, person_id, "crowd", 600)
    with db.session() as session:
        frames = frames_of(session, assignment.rollout_id)
        by_t = {f.t: f.id for f in frames}
        submit_labels(
            session,
            assignment.id,
            person_id,
            [(f.id, f.policy_control) for f in frames],
            unsure=[by_t[t] for t in unsure_steps],
        )
    return assignment.rollout_id, by_t


def reject(db, run_id: int, reviewer_id: int, rollout_id: int, steps=None) -> None:
    """The admin rejects the labels of the roll-out at `steps` (all of them when None)."""
    with db.session() as session:
        rows = session.execute(
            select(Label.id, Label.frame_id).where(
                Label.run_id == run_id, Label.rollout_id == rollout_id
            )
        ).all()
        t_of = {f.id: f.t for f in frames_of(session, rollout_id)}
        for label_id, frame_id in rows:
            if steps is None or t_of[frame_id] in steps:
                review_label(session, label_id, "rejected", reviewer_id)


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)  # the same code on PostgreSQL
def test_rejected_and_unsure_frames_leave_training_and_an_all_rejected_round_trains_nothing(
    db, settings, make_worker, make_run
):
    run_id = make_run(tiers=[{"tier": "crowd", "demos": 2}], rollouts_per_round=1)
    with db.session() as session:
        crowd = create_person(session, "cara", PASSWORD, "crowd", settings).id
        admin = create_person(session, "boss", PASSWORD, "admin", settings).id
    worker = make_worker()
    worker.run(idle_exit_seconds=1.0)

    # Round 1: frame 5 "I can't tell" (no label), the labels at steps 10 and 70 rejected.
    rollout_1, _ = submit_the_rollout_in_hand(db, crowd, unsure_steps=[5])
    reject(db, run_id, admin, rollout_1, steps={10, 70})
    charged, labels = ledger(db, run_id), label_count(db, run_id)
    assert labels == T - 1 and [e[3] for e in charged] == [T - 1]
    worker.run(idle_exit_seconds=1.0)
    with db.session(write=False) as session:
        loop = get_run_loop(session, run_id)
        first = loop.dagger_state["history"][0]
        assert (first["labels"], first["left_out"], first["trained"]) == (T - 3, 3, True)
        dataset = load_dataset(settings, loop.dataset_key)
        assert sorted(dataset.ts.tolist()) == [t for t in range(T) if t not in (5, 10, 70)]
        assert get_run(session, run_id).status == "waiting_for_labels"

    # Round 2: every label rejected before training.
    rollout_2, _ = submit_the_rollout_in_hand(db, crowd)
    reject(db, run_id, admin, rollout_2)
    charged, labels = ledger(db, run_id), label_count(db, run_id)
    worker.run(idle_exit_seconds=1.0)
    with db.session(write=False) as session:
        run = get_run(session, run_id)
        assert (run.status, run.error) == ("done", None)
        loop = get_run_loop(session, run_id)
        second = loop.dagger_state["history"][1]
        assert (second["labels"], second["left_out"], second["trained"]) == (0, T, False)
        assert second["loss"] is None and second["advance"] == "demos_exhausted"
        assert second["policy_version"] == first["policy_version"] == 1
        versions = session.scalars(
            select(PolicyVersion.version).where(PolicyVersion.run_id == run_id)
        ).all()
        assert sorted(versions) == [0, 1]  # no version for the round that trained nothing
        # Its data is not in the aggregated dataset either.
        assert len(load_dataset(settings, loop.dataset_key)) == T - 3
        assert session.scalar(
            select(func.count()).select_from(LabelTask).where(LabelTask.run_id == run_id)
        )
    # Append-only: the ledger and the labels are as they were; the exports leave the rejected
    # labels out.
    assert ledger(db, run_id) == charged and label_count(db, run_id) == labels == 2 * T - 1
    exported = list(DatasetQuery(db, run_id).rows())
    assert len(exported) == T - 3
    assert {r.rollout_id for r in exported} == {rollout_1}

    # The admin is told: through the API and on the run's page, under the round.
    app = create_app(settings)
    with TestClient(app) as client:
        r = client.post("/api/v1/auth/token", data={"username": "boss", "password": PASSWORD})
        headers = {"Authorization": f"Bearer {r.json()['access_token']}"}
        rounds = client.get(f"/api/v1/runs/{run_id}/rounds", headers=headers).json()["rounds"]
        assert [(r["left_out"], r["trained"], r["loss"] is None) for r in rounds] == [
            (3, True, False),
            (T, False, True),
        ]
        page = client.get("/login")
        csrf = re.search(r'name="csrf_token" value="([0-9a-f]+)"', page.text)[1]
        form = {"username": "boss", "password": PASSWORD, "csrf_token": csrf}
        assert client.post("/login", data=form, follow_redirects=False).status_code == 303
        text = " ".join(client.get(f"/admin/runs/{run_id}").text.split())
        assert "3 frames left out" in text
        assert f"{T} frames left out" in text and "the policy was not retrained" in text
    app.state.db.dispose()
