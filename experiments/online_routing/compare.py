"""One per-state run, the same settings twice: the offline loop (`run_offline`, as `ladder train`
runs it) and the worker as a process (`ladder worker` on a fresh SQLite database, as `POST /runs`
starts it). Prints, for each, what each tier labelled and was paid, what the gate left, the
routing's measured misses and false alarms, and the final test-set score with its 95% bootstrap
interval over the test configurations (one run seed). SIMULATION: every tier here is a
simulated supervisor.

    .venv/bin/python experiments/online_routing/compare.py [--out experiments/online_routing]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from backend.learning.dagger import run_offline
from backend.learning.evaluation import evaluate, score_confidence_interval
from backend.learning.policy import PolicyController
from backend.learning.spec import RunSpec
from backend.sim.scenes import TEST_SET

SETTINGS = {
    "name": "online routing check",
    "tiers": [{"tier": "sim_crowd", "demos": 12}],
    "routes": ["analytical"],
    "rollouts_per_round": 4,
    "max_rounds_per_tier": 3,
    "epsilon": 0.0,
    "overlap_rollouts": 4,
    "audit_rate": 0.2,
    "max_miss": 0.1,
    "members": 3,
    "gate_rate": 0.3,
    "seed": 2026,
    "eval_configs": 20,
}


def summary(history: list[dict], outcomes: list[int], seconds: float) -> dict:
    pairs: dict[str, dict[str, int]] = {}
    for r in history:
        for p in (r.get("routing") or {}).get("pairs") or []:
            pooled = pairs.setdefault(
                p["pair"], {"positives": 0, "misses": 0, "negatives": 0, "false_alarms": 0}
            )
            for k in pooled:
                pooled[k] += p[k]
    bought: dict[str, int] = {}
    for r in history:
        for tier, n in r["bought"].items():
            bought[tier] = bought.get(tier, 0) + n
    lo, hi = score_confidence_interval(outcomes)
    return {
        "score": float(np.mean(outcomes)),
        "score_ci95": [round(lo, 3), round(hi, 3)],  # bootstrap over the test configurations
        "outcomes": [int(o) for o in outcomes],
        "cost": round(sum(r["cost"] for r in history), 4),
        "bought": bought,
        "visited": sum(r["routing"]["visited"] for r in history),
        "labelled": sum(r["routing"]["labelled"] for r in history),
        "labelled_by": [r["routing"]["labelled_by"] for r in history],
        "pairs": pairs,
        "seconds": round(seconds),
    }


def offline() -> dict:
    start = time.perf_counter()
    policy, history = run_offline(RunSpec.model_validate(SETTINGS), progress=False)
    result = evaluate(PolicyController(policy), TEST_SET[: SETTINGS["eval_configs"]])
    return summary([r.to_dict() for r in history], result.outcomes, time.perf_counter() - start)


def online() -> dict:
    from backend.db.migrate import upgrade
    from backend.db.online import get_run_loop
    from backend.db.policies import scores_for_run
    from backend.db.runs import create_run, get_run
    from backend.db.schemas import RunCreate
    from backend.db.session import Database

    folder = Path(tempfile.mkdtemp(prefix="ladder-online-routing-"))
    url = f"sqlite:///{folder / 'ladder.db'}"
    upgrade(url)
    db = Database(url)
    with db.session() as session:
        run_id = create_run(session, RunCreate(**SETTINGS)).id
    env = {k: v for k, v in os.environ.items() if not k.startswith("LADDER_")}
    env.update(DATABASE_URL=url, LADDER_DATA_DIR=str(folder), LADDER_WORKER_POLL_SECONDS="0.2")
    start = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "backend", "worker", "--idle-exit", "5"], env=env, check=True
    )
    seconds = time.perf_counter() - start
    with db.session(write=False) as session:
        run = get_run(session, run_id)
        if run.status != "done":
            raise SystemExit(f"run {run_id} is {run.status}: {run.error}")
        history = get_run_loop(session, run_id).dagger_state["history"]
        outcomes = scores_for_run(session, run_id)[-1].outcomes
    return summary(history, outcomes, seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent)
    args = parser.parse_args()
    results = {"settings": SETTINGS, "offline": offline(), "online": online()}
    print(json.dumps(results, indent=1))
    (args.out / "results.json").write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
