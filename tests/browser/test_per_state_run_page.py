"""A per-state run driven by the real worker (in-process, on the browser server's database),
then its run page in Chromium: how many states each tier labelled and the routing's measured
miss and false-alarm rates, as the rounds' records hold them."""

from __future__ import annotations

import pytest
from browser_helpers import screenshot, sign_in
from sqlalchemy import update

from backend.db.frame_routes import route_counts
from backend.db.models import Run
from backend.db.online import get_run_loop
from backend.db.runs import create_run
from backend.db.schemas import RunCreate
from worker.handlers import HANDLERS, Sweep
from worker.loop import Worker
from worker.settings import WorkerSettings

pytestmark = pytest.mark.browser

ROUTED = {
    "name": "routed online",
    "tiers": [{"tier": "sim_crowd", "demos": 4}],
    "routes": ["analytical"],
    "rollouts_per_round": 2,
    "max_rounds_per_tier": 2,
    "overlap_rollouts": 2,
    "audit_rate": 0.3,
    "max_miss": 0.5,
    "members": 2,
    "gate_rate": 0.5,
    "seed": 7,
    "epsilon": 0.0,
    "min_iterations": 2,
    "max_iterations": 2,
    "batch_size": 16,
    "eval_configs": 1,
    "clutter": [0, 2],
}


def test_the_run_page_shows_states_per_tier_and_the_routings_miss_rate(server, data, page):
    with server.db.session() as s:
        s.execute(update(Run).where(Run.status != "done").values(status="done"))
        run_id = create_run(s, RunCreate(**ROUTED)).id
    fast = WorkerSettings(poll_seconds=0.05, sweep_seconds=0.1, heartbeat_seconds=0.3)
    Worker(server.db, server.settings, fast, handlers=HANDLERS, sweep=Sweep()).run(
        idle_exit_seconds=1.0
    )
    with server.db.session(write=False) as s:
        counts = route_counts(s, run_id)
        pairs = get_run_loop(s, run_id).dagger_state["history"][-1]["routing"]["pairs"]
    assert counts["labelled_by"].get("analytical", 0) > 0  # some states went the cheap way

    sign_in(page, server, data.person("admin"))
    page.goto(server.url(f"/admin/runs/{run_id}"))
    table = page.locator("#per-state-table")
    for tier in ("analytical", "sim_crowd"):
        row = table.locator(f"tr[data-tier='{tier}'] td")
        assert row.nth(1).inner_text() == str(counts["labelled_by"].get(tier, 0))
        assert row.nth(2).inner_text() == str(counts["routed_to"].get(tier, 0))
    gated = table.locator("tr[data-tier='none'] td").nth(1).inner_text()
    assert gated == str(counts["visited"] - counts["labelled"])
    (pair,) = pairs  # one round routed (the second), one pair
    row = page.locator("#routing-errors-table tr[data-pair='analytical->sim_crowd'] td")
    assert row.nth(1).inner_text() == str(pair["positives"])
    assert row.nth(2).inner_text() == str(pair["misses"])
    if pair["positives"]:
        assert row.nth(3).inner_text() == f"{100 * pair['miss_rate']:.0f}%"
    gated_in_round_2 = page.locator("#rounds-table .round-note").inner_text()
    assert "not labelled (the gate)" in gated_in_round_2 and "rejected" not in gated_in_round_2
    screenshot(page, "console-run-per-state", full_page=True)
