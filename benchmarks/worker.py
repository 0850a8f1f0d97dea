"""Worker throughput on PostgreSQL with 1, 2 and 4 workers, and a small demo run from start to done.

    .venv/bin/python benchmarks/worker.py [--workers 1,2,4] [--rollouts 12] [--reps 2] [--no-demo]
        [--pg-admin postgresql://postgres@127.0.0.1:5432/test] [--json out.json]

Throughput: for each worker count, a fresh PostgreSQL database and that many `ladder worker`
processes (one torch thread each) drive a programmatic run with one big analytical round of
--rollouts roll-outs: each is a roll-out job (simulate 100 steps with the policy, render, store
100 PNG frames and world snapshots) and a label job (the analytical supervisor labels the 100
frames from their snapshots, charged to the ledger). The window is from the moment the round's
roll-out jobs are queued to the last label committed; roll-outs/s and labels/s are over it.

Demo: the `ladder up` demo run (analytical -> crowd -> expert, DEMO_RUN in backend/cli/up.py) on
SQLite with one worker, a server and bots at full speed (2 crowd bots, 1 expert bot), timed from
creation to done, with its timeline: tiers, rounds, scores and cumulative costs.

Noisy on a shared machine: compare the rows of one run with each other, not with other runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import psycopg
from sqlalchemy import select

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend.cli.up import DEMO_RUN  # noqa: E402
from backend.db.models import Job, Run  # noqa: E402
from backend.db.runs import create_run  # noqa: E402
from backend.db.schemas import RunCreate  # noqa: E402
from backend.db.session import Database  # noqa: E402
from backend.sim.limits import T  # noqa: E402
from worker.local import LocalSystem  # noqa: E402

# Two training iterations a round and one test configuration per evaluation: the benchmark
# measures the roll-out and label jobs' throughput, not training.
THROUGHPUT_SETTINGS = {
    "min_iterations": 2,
    "max_iterations": 2,
    "batch_size": 32,
    "eval_configs": 1,
}


def pg_database(admin_url: str, name: str) -> str:
    with psycopg.connect(admin_url, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        conn.execute(f'CREATE DATABASE "{name}"')
    host = admin_url.split("://", 1)[1].rsplit("/", 1)[0]
    return f"postgresql+psycopg://{host}/{name}"


def drop_database(admin_url: str, name: str) -> None:
    with psycopg.connect(admin_url, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def wait_run(db: Database, run_id: int, timeout: float) -> Run:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with db.session(write=False) as session:
            run = session.get(Run, run_id)
            if run.status in ("done", "failed"):
                if run.status == "failed":
                    raise RuntimeError(f"run {run_id} failed: {run.error}")
                return run
        time.sleep(0.5)
    raise RuntimeError(f"run {run_id} not done after {timeout}s")


def throughput(workers: int, rollouts: int, admin_url: str, root: Path) -> dict[str, Any]:
    name = f"ladder_bench_worker_{os.getpid()}_{workers}"
    url = pg_database(admin_url, name)
    system = LocalSystem(root / f"w{workers}", url)
    try:
        system.prepare()
        db = Database(url)
        with db.session() as session:
            run_id = create_run(
                session,
                RunCreate(
                    name=f"throughput x{workers}",
                    tiers=[{"tier": "analytical", "demos": rollouts}],
                    rollouts_per_round=rollouts,
                    epsilon=0.0,
                    **THROUGHPUT_SETTINGS,
                ),
            ).id
        started = time.monotonic()
        for i in range(workers):
            system.start_worker(f"worker-{i + 1}")
        wait_run(db, run_id, timeout=1800)
        total = time.monotonic() - started
        with db.session(write=False) as session:
            jobs = list(session.scalars(select(Job).where(Job.run_id == run_id)))
        plan = next(j for j in jobs if j.kind == "plan_round")
        labels = [j for j in jobs if j.kind == "label"]
        window = (max(j.finished_at for j in labels) - plan.finished_at).total_seconds()
        db.dispose()
        return {
            "workers": workers,
            "rollouts": rollouts,
            "window_s": window,
            "rollouts_per_s": rollouts / window,
            "labels_per_s": rollouts * T / window,
            "run_total_s": total,
            "retries": sum(max(j.attempts - 1, 0) for j in jobs),
        }
    finally:
        system.close()
        drop_database(admin_url, name)


def demo(root: Path) -> dict[str, Any]:
    system = LocalSystem(root / "demo", f"sqlite:///{root / 'demo' / 'ladder.db'}")
    try:
        system.prepare(bots={"crowd": 2, "expert": 1})
        system.start_server()
        admin = system.admin()
        started = time.monotonic()
        response = admin.post("/api/v1/runs", json=DEMO_RUN)
        response.raise_for_status()
        run_id = response.json()["id"]
        system.start_worker("worker-1")
        system.start_bots("crowd", 2, expert_effort=None)
        system.start_bots("expert", 1, expert_effort=None)
        system.wait_for(
            lambda: admin.get(f"/api/v1/runs/{run_id}").json()["status"] in ("done", "failed"),
            3600,
            "the demo run",
            every=1.0,
        )
        elapsed = time.monotonic() - started
        run = admin.get(f"/api/v1/runs/{run_id}").json()
        if run["status"] != "done":
            raise RuntimeError(f"demo run failed: {run['error']}")
        return {
            "seconds": elapsed,
            "rounds": admin.get(f"/api/v1/runs/{run_id}/rounds").json()["rounds"],
            "scores": admin.get(f"/api/v1/runs/{run_id}/scores").json(),
            "costs": admin.get(f"/api/v1/runs/{run_id}/costs").json(),
        }
    finally:
        system.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", default="1,2,4", help="worker counts, comma-separated")
    parser.add_argument("--rollouts", type=int, default=12, help="roll-outs in the timed round")
    parser.add_argument(
        "--reps", type=int, default=2, help="rounds over the worker counts; medians are shown"
    )
    parser.add_argument(
        "--pg-admin",
        default=os.environ.get("LADDER_TEST_PG_ADMIN", "postgresql://postgres@127.0.0.1:5432/test"),
    )
    parser.add_argument("--no-demo", action="store_true")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args()
    counts = [int(x) for x in args.workers.split(",")]
    results: dict[str, Any] = {"cpus": os.cpu_count(), "throughput": []}
    with tempfile.TemporaryDirectory(prefix="ladder-bench-") as tmp:
        root = Path(tmp)
        print(
            f"PostgreSQL, {args.rollouts} analytical roll-outs (x{T} frames), "
            f"{os.cpu_count()} CPUs",
            flush=True,
        )
        print(
            f"{'workers':>7} {'roll-outs/s':>12} {'labels/s':>9} {'speed-up':>9} "
            f"{'window s':>9} {'run s':>7} {'retries':>8}",
            flush=True,
        )
        rows: dict[int, list[dict[str, Any]]] = {n: [] for n in counts}
        for _ in range(args.reps):  # interleaved, so drifting load hits every count alike
            for n in counts:
                rows[n].append(throughput(n, args.rollouts, args.pg_admin, root))
        base = None
        for n in counts:
            row = {
                key: statistics.median(r[key] for r in rows[n])
                for key in ("window_s", "rollouts_per_s", "labels_per_s", "run_total_s")
            }
            row.update(workers=n, retries=sum(r["retries"] for r in rows[n]), reps=rows[n])
            base = base or row["rollouts_per_s"]
            row["speedup"] = row["rollouts_per_s"] / base
            results["throughput"].append(row)
            print(
                f"{n:>7} {row['rollouts_per_s']:>12.2f} {row['labels_per_s']:>9.1f} "
                f"{row['speedup']:>8.2f}x {row['window_s']:>9.1f} {row['run_total_s']:>7.1f} "
                f"{row['retries']:>8}",
                flush=True,
            )
        if not args.no_demo:
            result = demo(root)
            results["demo"] = result
            print(
                f"\ndemo run (SQLite, 1 worker, bots at full speed): start to done in "
                f"{result['seconds']:.0f}s",
                flush=True,
            )
            print(f"{'version':>7} {'tier':>10} {'round':>5} {'cum. cost':>9} {'score':>6}")
            for s in result["scores"]:
                print(
                    f"{s['policy_version']:>7} {s['tier']:>10} {s['round']:>5} "
                    f"{s['cumulative_cost']:>9.3f} {s['score']:>6.2f}"
                )
            for r in result["rounds"]:
                moved = f" -> moved up ({r['advance']})" if r["advance"] else ""
                print(
                    f"  {r['tier']} round {r['round']}: {r['demos']} demos, loss "
                    f"{r['loss']:.3f}{moved}"
                )
            costs = result["costs"]
            print(
                "  cost by tier: "
                + ", ".join(
                    f"{t} {c['demos']} demos {c['cost']:.2f}" for t, c in costs["by_tier"].items()
                )
                + f"; total {costs['total']:.2f}"
            )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
