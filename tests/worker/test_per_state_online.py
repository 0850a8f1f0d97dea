"""A per-state run online, driven in-process by the real handlers: the worker gates and routes
each stored roll-out (analytical beneath sim_crowd), each tier labels only the frames sent to
it, the ledger charges those labels, and the round trains on each frame's own tier's label."""

from __future__ import annotations

import pytest
from sqlalchemy import func, select

from backend.db.frame_routes import route_counts
from backend.db.ledger import costs_for_run
from backend.db.models import FrameRoute, Label, Rollout
from backend.db.online import get_run_loop, round_rollouts
from backend.db.runs import get_run
from backend.sim.limits import T
from backend.supervisors.tiers import cost_per_label

pytestmark = pytest.mark.slow

PER_STATE = {
    "tiers": [{"tier": "sim_crowd", "demos": 6}],
    "routes": ["analytical"],
    "rollouts_per_round": 2,
    "max_rounds_per_tier": 3,
    "overlap_rollouts": 2,
    "audit_rate": 0.3,
    "max_miss": 0.5,
    "members": 2,
    "gate_rate": 0.5,
    "risk_rate": 0.2,
    "seed": 7,
}


def test_a_routed_gated_run_labels_per_state_and_charges_what_it_bought(
    db, make_worker, make_run, settings
):
    run_id = make_run(**PER_STATE)
    make_worker().run(idle_exit_seconds=1.0)
    # The routing saved after each round is kept only while the next round may read it: after
    # the last round, none.
    assert list((settings.data_dir / "routing" / f"run-{run_id}").iterdir()) == []
    with db.session(write=False) as session:
        run = get_run(session, run_id)
        assert (run.status, run.error) == ("done", None)
        history = get_run_loop(session, run_id).dagger_state["history"]
        assert [r["global_round"] for r in history] == [1, 2, 3]
        routes = list(session.scalars(select(FrameRoute).where(FrameRoute.run_id == run_id)))
        frames = 6 * T
        assert len(routes) == frames
        # Round 1 is the overlap sample: every frame labelled by both tiers.
        first = [r for r in routes if r.rollout_id in _round_rollouts(session, run_id, 1)]
        assert len(first) == 2 * T and all(r.audited for r in first)
        # Later rounds: the gate leaves about half unlabelled (novelty 0.5, risk besides).
        later = [r for r in routes if r not in first]
        unlabelled = sum(r.chosen is None for r in later)
        assert 0 < unlabelled < len(later)
        # Labels stored are exactly those bought: chosen or audited, per tier.
        for tier in ("analytical", "sim_crowd"):
            stored = session.scalar(
                select(func.count())
                .select_from(Label)
                .where(Label.run_id == run_id, Label.tier == tier)
            )
            bought = sum(r.audited or r.chosen == tier for r in routes)
            assert stored == bought, tier
            by_tier = costs_for_run(session, run_id).by_tier
            assert by_tier[tier].labels == bought
            assert by_tier[tier].cost == pytest.approx(bought * cost_per_label(tier))
            assert sum(r["bought"].get(tier, 0) for r in history) == bought
        assert sum(r["cost"] for r in history) == pytest.approx(
            costs_for_run(session, run_id).total
        )
        counts = route_counts(session, run_id)
        assert counts["visited"] == frames
        assert counts["labelled"] == sum(r.chosen is not None for r in routes)
        assert all(r["routing"]["visited"] == 2 * T for r in history)
        unlabelled = select(func.count()).select_from(Rollout).where(Rollout.run_id == run_id)
        assert session.scalar(unlabelled.where(Rollout.status != "labelled")) == 0


def _round_rollouts(session, run_id: int, g: int) -> set[int]:
    return {r.rollout_id for r in round_rollouts(session, run_id, g)}
