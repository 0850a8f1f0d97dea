"""Online runs driven in-process by the real handlers: a programmatic run from start to done,
every job run a second time adding nothing, and a budget that trims and ends the run."""

from __future__ import annotations

import pytest
from sqlalchemy import func, select

from backend.db.jobs import enqueue_job
from backend.db.ledger import costs_for_run
from backend.db.models import CostEntry, Evaluation, Job, Label, PolicyVersion, Rollout
from backend.db.online import get_run_loop
from backend.db.policies import scores_for_run
from backend.db.runs import get_run
from backend.sim.limits import T

pytestmark = pytest.mark.slow


def counts(db, run_id: int) -> dict[str, int]:
    tables = {
        "rollouts": Rollout,
        "labels": Label,
        "ledger": CostEntry,
        "policies": PolicyVersion,
        "evaluations": Evaluation,
    }
    with db.session(write=False) as session:
        return {
            name: session.scalar(
                select(func.count()).select_from(model).where(model.run_id == run_id)
            )
            for name, model in tables.items()
        }


def test_a_programmatic_run_goes_to_done_and_every_job_run_again_adds_nothing(
    db, make_worker, make_run
):
    run_id = make_run()
    worker = make_worker()
    worker.run(idle_exit_seconds=1.0)
    with db.session(write=False) as session:
        run = get_run(session, run_id)
        assert (run.status, run.current_tier, run.error) == ("done", "analytical", None)
        costs = costs_for_run(session, run_id)
        assert costs.by_tier["analytical"].demos == 2
        assert costs.by_tier["analytical"].labels == 2 * T
        assert costs.total == pytest.approx(0.02)
        scores = scores_for_run(session, run_id)
        assert [(e.policy_version, e.cumulative_cost) for e in scores] == [(0, 0.0), (1, 0.02)]
        loop = get_run_loop(session, run_id)
        assert loop.finished and loop.plan is None
        assert [r["advance"] for r in loop.dagger_state["history"]] == ["demos_exhausted"]
        kinds = [j.kind for j in session.scalars(select(Job).where(Job.run_id == run_id))]
    # One round: the last tier's demonstrations are used up after it, so no second plan.
    assert sorted(kinds) == sorted(
        [
            "start_run",
            "evaluate",
            "plan_round",
            "rollout",
            "rollout",
            "label",
            "label",
            "train",
            "evaluate",
        ]
    )
    assert counts(db, run_id) == {
        "rollouts": 2,
        "labels": 2 * T,
        "ledger": 2,
        "policies": 2,
        "evaluations": 2,
    }
    before = counts(db, run_id)
    with db.session() as session:
        done = list(session.scalars(select(Job).where(Job.run_id == run_id)))
        # The same work again, as a retry that lost the race would run it (no key: a new job).
        for original in done:
            enqueue_job(session, original.kind, dict(original.payload), run_id=run_id)
    worker.run(idle_exit_seconds=1.0)
    assert counts(db, run_id) == before
    with db.session(write=False) as session:
        again = session.scalars(
            select(Job).where(Job.run_id == run_id, Job.idempotency_key.is_(None))
        ).all()
        assert len(again) == len(done)
        assert all(j.status == "done" and "skipped" in (j.result or {}) for j in again)
        assert get_run(session, run_id).status == "done"


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)  # the same code on PostgreSQL
def test_a_budget_trims_the_last_round_and_finishes_the_run(db, make_worker, make_run):
    # 0.01 per analytical demonstration: two in round 1, then only one more is affordable.
    run_id = make_run(
        tiers=[{"tier": "analytical", "demos": 10}], budget=0.03, max_rounds_per_tier=5
    )
    make_worker().run(idle_exit_seconds=1.0)
    with db.session(write=False) as session:
        run = get_run(session, run_id)
        assert run.status == "done"
        assert costs_for_run(session, run_id).total == pytest.approx(0.03)
        loop = get_run_loop(session, run_id)
        assert loop.dagger_state["stopped"] == "budget"
        assert [r["demos"] for r in loop.dagger_state["history"]] == [2, 1]
        assert [e.policy_version for e in scores_for_run(session, run_id)] == [0, 1, 2]


def test_a_stored_run_whose_settings_no_longer_validate_fails_naming_the_setting(
    db, make_worker, make_run
):
    # POST /runs validates every setting; a run stored by an older version may not.
    run_id = make_run()
    with db.session() as session:
        run = get_run(session, run_id)
        run.options = {**run.options, "batch_size": 0}
    make_worker().run(idle_exit_seconds=0.5)
    with db.session(write=False) as session:
        run = get_run(session, run_id)
        assert run.status == "failed"
        assert "batch_size" in run.error
        start = session.scalars(select(Job).where(Job.kind == "start_run")).one()
        assert (start.status, start.attempts) == ("failed", 1)  # final: not retried
