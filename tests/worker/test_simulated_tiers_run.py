"""`ladder worker` as a process drives an online run of the simulated tiers, sim_crowd then
sim_expert, from start to done: roll-outs stored with their seeds unchanged (the upper half of the
unsigned range included), labelled from their world snapshots, trained, evaluated."""

from __future__ import annotations

import pytest
from sqlalchemy import select
from test_signals import run_to_the_end, start_worker

from backend.db.ledger import costs_for_run
from backend.db.models import Job, Rollout
from backend.db.online import get_run_loop
from backend.db.policies import scores_for_run
from backend.db.runs import get_run
from backend.sim.seeds import derive_seed
from backend.supervisors.tiers import COST_PER_DEMO

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"], indirect=True)]

SEED = 0  # both rounds' roll-out seeds are >= 2**31: a signed 32-bit column would fold them


def run_a_worker_process_to_done(db, settings, tmp_path, run_id: int) -> None:
    """`ladder worker` as a process until the run is over, which must be done."""
    worker = start_worker(settings, tmp_path, "--idle-exit", "3")
    run_to_the_end(db, run_id, worker, timeout=240)
    log = (tmp_path / "worker.log").read_text()
    with db.session(write=False) as session:
        run = get_run(session, run_id)
        assert run.status == "done", f"{run.status}: {run.error}\n{log[-3000:]}"


def test_a_worker_process_runs_sim_crowd_then_sim_expert_to_done(db, make_run, settings, tmp_path):
    assert all(derive_seed(SEED, g, 0) >= 2**31 for g in (1, 2))
    run_id = make_run(
        tiers=[{"tier": "sim_crowd", "demos": 1}, {"tier": "sim_expert", "demos": 1}],
        rollouts_per_round=1,
        max_rounds_per_tier=1,
        seed=SEED,
        # A small look-ahead keeps the simulated expert's labelling quick; the loop is the same.
        supervisors={"sim_expert": {"samples": 2, "elites": 1, "iterations": 1, "horizon": 5}},
    )
    run_a_worker_process_to_done(db, settings, tmp_path, run_id)
    with db.session(write=False) as session:
        jobs = list(session.scalars(select(Job).where(Job.run_id == run_id)))
        assert {j.status for j in jobs} == {"done"}
        assert all(j.attempts == 1 for j in jobs), [(j.kind, j.last_error) for j in jobs]
        seeds = session.scalars(
            select(Rollout.seed).where(Rollout.run_id == run_id).order_by(Rollout.id)
        )
        assert list(seeds) == [derive_seed(SEED, 1, 0), derive_seed(SEED, 2, 0)]
        history = get_run_loop(session, run_id).dagger_state["history"]
        assert [(r["tier"], r["labels"]) for r in history] == [
            ("sim_crowd", 100),
            ("sim_expert", 100),
        ]
        by_tier = costs_for_run(session, run_id).by_tier
        for tier in ("sim_crowd", "sim_expert"):
            assert (by_tier[tier].labels, by_tier[tier].demos) == (100, 1)
            assert by_tier[tier].cost == pytest.approx(COST_PER_DEMO[tier])
        assert [s.policy_version for s in scores_for_run(session, run_id)] == [0, 1, 2]


def test_a_worker_process_routes_a_per_state_run_to_done(db, make_run, settings, tmp_path):
    """`ladder worker` as a process on a run labelled per state: analytical beneath sim_crowd,
    the overlap round labelled by both, the next round routed and gated."""
    run_id = make_run(
        tiers=[{"tier": "sim_crowd", "demos": 2}],
        routes=["analytical"],
        rollouts_per_round=1,
        max_rounds_per_tier=2,
        overlap_rollouts=1,
        audit_rate=0.2,
        members=2,
        gate_rate=0.5,
        seed=SEED,
    )
    run_a_worker_process_to_done(db, settings, tmp_path, run_id)
    with db.session(write=False) as session:
        history = get_run_loop(session, run_id).dagger_state["history"]
        assert [r["bought"].get("analytical", 0) for r in history][0] == 100  # the overlap
        gated = history[1]["routing"]
        assert gated["labelled"] < gated["visited"] == 100
        by_tier = costs_for_run(session, run_id).by_tier
        assert sum(r["cost"] for r in history) == pytest.approx(
            sum(c.cost for c in by_tier.values())
        )
