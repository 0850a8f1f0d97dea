"""Load and soak (issue 12, build 2): N bots labelling flat out for D minutes on PostgreSQL, two
`ladder worker` processes driving a live run beside them, and a login flood in the middle third.

    nice -n 10 .venv/bin/python benchmarks/soak.py                  # 100 bots, 10 minutes
    nice -n 10 .venv/bin/python benchmarks/soak.py --bots 20 --minutes 2 --json soak.json
    .venv/bin/python benchmarks/soak.py --pace human    # 100 bots paced like people

The system, as real processes on a fresh PostgreSQL database (worker.local.LocalSystem): two
`ladder serve` processes on two ports (`ladder serve` is one uvicorn process; two of them share the
login throttle, revocations and the queue through the database as replicas behind a balancer
would), the bots split between them, and two `ladder worker` processes.

Work: the bots are backend.bots.Bot, the code `ladder bots` runs, at `--pace fast` (or, with
`--pace human`, waiting like people between frames: a load these cores can hold), signed in as
crowd accounts, in several client processes (threads in each). Most of them label a queue of
crowd roll-outs seeded in the database and topped up while it runs (so they never wait for
work: two workers on two shared cores make far fewer roll-outs than 100 bots label); their frames
carry no recorded world, so those bots keep the policy's proposal (Bot._label), but they still
fetch every frame's PNG and decode it, as the bot does. `--live-bots` of them label the live run:
analytical roll-outs labelled by the workers, then crowd rounds (roll-out, label, train,
evaluate), with world snapshots, the simulated crowd's controls and quality frames.

The login flood: `--flood-clients` clients signing in flat out with random usernames and wrong
passwords, from random addresses behind a trusted proxy (LADDER_TRUSTED_PROXIES=127.0.0.1 and
X-Forwarded-For), so the per-address throttle does not stop it and every attempt costs a
password hash (the servers hash at the default argon2 cost unless --cheap-hashes).

Afterwards, with everything stopped: labels acknowledged (answers counted by the bots) = people's
labels stored = the labels their ledger rows charge, ledger rows = acknowledged submissions, no
frame labelled twice by a tier, every label's charge present; and for the workers' labels, labels
stored = labels charged. Printed: throughput, p50/p99 and error rate per endpoint over the whole
run and before / during / after the flood, the flood's own answers, the jobs the workers did.
Exit status 1 if an invariant fails.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import random
import re
import secrets
import shutil
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psycopg

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend.bots import PACES  # noqa: E402
from backend.db.rollouts import random_frames  # noqa: E402
from backend.health import wait_until_healthy  # noqa: E402
from worker.local import BOT_PASSWORD, LocalSystem, free_port  # noqa: E402

PG_ADMIN = os.environ.get("LADDER_BENCH_PG_ADMIN", "postgresql://postgres@127.0.0.1:5432/test")
API = "/api/v1"
P99_TARGET_MS = 200.0

# The live run: a few analytical demonstrations (labelled by the workers), then crowd rounds for
# the live bots; a small network and one test configuration per evaluation, so every job kind
# (start_run, plan_round, rollout, label, train, evaluate) comes round often.
LIVE_RUN = {
    "name": "soak live run",
    "tiers": [{"tier": "analytical", "demos": 4}, {"tier": "crowd", "demos": 10_000}],
    "strategy": "transfer_agree",
    "epsilon": 0.0,
    "rollouts_per_round": 4,
    "max_rounds_per_tier": 1_000,
    "seed": 11,
    "min_iterations": 2,
    "max_iterations": 2,
    "batch_size": 32,
    "eval_configs": 1,
    "clutter": [0, 3],
}


# ---- the database: a fresh PostgreSQL database and the seeded queue ----------------------------


def pg_database(name: str) -> str:
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        conn.execute(f'CREATE DATABASE "{name}"')
    return f"postgresql+psycopg://{PG_ADMIN.split('://', 1)[1].rsplit('/', 1)[0]}/{name}"


def drop_pg_database(name: str) -> None:
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


class SeededQueue:
    """A crowd run whose roll-outs are queued for people: one real roll-out's frames (stored
    once, content-addressed) copied into as many roll-outs as the bots need."""

    def __init__(self, database_url: str, frames_dir: Path):
        from backend.db.frames import FrameStore
        from backend.db.rollouts import create_rollout, frames_of
        from backend.db.runs import create_run
        from backend.db.schemas import RunCreate
        from backend.db.session import Database

        self.db = Database(database_url)
        with self.db.session() as session:
            run = create_run(
                session,
                RunCreate(name="soak queue", tiers=[{"tier": "crowd", "demos": 1_000_000}]),
            )
            first = create_rollout(
                session, run.id, 0, None, random_frames(), FrameStore(frames_dir), tier="crowd"
            )
            # Running, with no loop state: the workers' sweeps leave it alone (they start
            # pending runs and drive those with a plan), and its tasks are handed out.
            run.status = "running"
            self.run_id = run.id
            self.template = [
                (f.t, f.image_key, f.state, f.policy_control) for f in frames_of(session, first.id)
            ]
            self._queue(session, [first.id])

    def _queue(self, session: Any, rollout_ids: list[int]) -> None:
        from backend.db.models import LabelTask

        session.execute(
            LabelTask.__table__.insert(),
            [
                {"run_id": self.run_id, "rollout_id": r, "tier": "crowd", "status": "open"}
                for r in rollout_ids
            ],
        )

    def add(self, n: int) -> None:
        from backend.db.models import Frame, Rollout

        with self.db.session() as session:
            rollouts = [
                Rollout(run_id=self.run_id, round=0, tier="crowd", status="recorded")
                for _ in range(n)
            ]
            session.add_all(rollouts)
            session.flush()
            session.execute(
                Frame.__table__.insert(),
                [
                    {"rollout_id": r.id, "t": t, "image_key": k, "state": s, "policy_control": c}
                    for r in rollouts
                    for t, k, s, c in self.template
                ],
            )
            self._queue(session, [r.id for r in rollouts])

    def open_tasks(self) -> int:
        with self.db.engine.connect() as conn:
            return conn.exec_driver_sql(
                "SELECT count(*) FROM label_tasks WHERE run_id = %s AND status = 'open'",
                (self.run_id,),
            ).scalar()


# ---- the bots: backend.bots.Bot with a client that times every request ----------------------

ROUTES: list[str] = []  # filled per process; records keep the index


def route_of(method: str, path: str) -> str:
    """`POST /assignments/{id}/labels`: the path template, ids replaced."""
    parts = []
    for part in path.removeprefix(API).split("/"):
        if re.fullmatch(r"\d+", part) or re.fullmatch(r"[0-9a-fA-F-]{16,}", part):
            part = "{id}"
        elif re.fullmatch(r"\d+\.png", part):
            part = "{id}.png"
        parts.append(part)
    return f"{method} {'/'.join(parts)}"


class TimedClient(httpx.Client):
    """An httpx client that records (route, status, seconds, end time) of every request; the
    status is 0 for a transport error (refused, reset, timed out)."""

    def __init__(self, *args: Any, records: list, routes: dict[str, int], **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.records = records
        self.routes = routes

    def send(self, request: httpx.Request, **kwargs: Any) -> httpx.Response:
        route = route_of(request.method, request.url.path)
        index = self.routes.setdefault(route, len(self.routes))
        t0 = time.perf_counter()
        try:
            response = super().send(request, **kwargs)
        except httpx.TransportError:
            self.records.append((index, 0, time.perf_counter() - t0, time.time()))
            raise
        self.records.append((index, response.status_code, time.perf_counter() - t0, time.time()))
        return response


def _bot_process(
    urls: list[str],
    names: list[str],
    run_ids: list[int],
    pace: str,
    go: Any,
    stop: Any,
    ready: Any,
    results: Any,
) -> None:
    from backend.bots import Bot, BotConfig

    records: list[tuple[int, int, float, float]] = []
    routes: dict[str, int] = {}
    halt = threading.Event()
    problems: list[str] = []
    bots = []
    for i, name in enumerate(names):
        config = BotConfig(
            url=urls[i % len(urls)],
            tier="crowd",
            username=name,
            password=BOT_PASSWORD,
            pace=pace,
            seed=int(name.rsplit("-", 1)[1]),
            run_id=run_ids[i],
            poll_seconds=0.5,
            timeout_seconds=60.0,
        )
        client = TimedClient(
            base_url=config.url, timeout=config.timeout_seconds, records=records, routes=routes
        )
        bots.append(Bot(config, client=client, stop=halt))

    signed_in = threading.Barrier(len(bots) + 1)

    def work(bot: Bot, delay: float) -> None:
        time.sleep(delay)
        try:
            bot.sign_in()
        except Exception as exc:  # noqa: BLE001 - reported, the bot sits out
            problems.append(f"{bot.config.username} sign-in: {exc!r}")
            signed_in.wait()
            return
        signed_in.wait()
        go.wait()
        while not halt.is_set():
            try:
                if not bot.label_one():
                    halt.wait(bot.config.poll_seconds)
            except Exception as exc:  # noqa: BLE001 - a person reloads the page and goes on
                if halt.is_set():
                    break  # stopped while waiting to retry
                problems.append(f"{bot.config.username}: {exc!r}"[:300])
                halt.wait(1.0)

    threads = [
        threading.Thread(target=work, args=(b, 0.05 * i), daemon=True) for i, b in enumerate(bots)
    ]
    for thread in threads:
        thread.start()
    signed_in.wait()
    ready.put(len([p for p in problems if "sign-in" in p]))
    stop.wait()
    halt.set()
    for thread in threads:
        thread.join(120)
    array = np.array(records, dtype=np.float64).reshape(-1, 4)
    results.put(
        {
            "routes": {i: r for r, i in routes.items()},
            "records": array,
            "stats": [
                {
                    "username": b.config.username,
                    "assignments": b.stats.assignments,
                    "labels": b.stats.labels,
                    "cost": b.stats.cost,
                    "conflicts": b.stats.conflicts,
                    "retried": b.stats.errors,
                    "unseen": b.stats.unseen,
                }
                for b in bots
            ],
            "problems": problems,
            "alive": sum(t.is_alive() for t in threads),
        }
    )


# ---- the login flood ----------------------------------------------------------------------------


def _flood_process(urls: list[str], clients: int, start: float, end: float, results: Any) -> None:
    import asyncio

    import aiohttp

    async def attacker(session: aiohttp.ClientSession, url: str, out: list) -> None:
        rng = random.Random(secrets.randbits(64))
        while time.time() < end:
            address = f"10.{rng.randrange(256)}.{rng.randrange(256)}.{rng.randrange(1, 255)}"
            form = {"username": f"flood-{secrets.token_hex(6)}", "password": secrets.token_hex(8)}
            t0 = time.perf_counter()
            try:
                async with session.post(
                    f"{url}{API}/auth/token", data=form, headers={"X-Forwarded-For": address}
                ) as r:
                    await r.read()
                    status = r.status
            except (TimeoutError, aiohttp.ClientError):
                status = 0
            out.append((status, time.perf_counter() - t0, time.time()))

    async def main() -> list:
        while time.time() < start:
            await asyncio.sleep(0.05)
        out: list = []
        timeout = aiohttp.ClientTimeout(total=60)
        connector = aiohttp.TCPConnector(limit=clients)
        async with aiohttp.ClientSession(connector=connector, timeout=timeout) as session:
            await asyncio.gather(
                *(attacker(session, urls[i % len(urls)], out) for i in range(clients))
            )
        return out

    results.put(np.array(asyncio.run(main()), dtype=np.float64).reshape(-1, 3))


# ---- figures --------------------------------------------------------------------------------


def _pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q) * 1000) if len(values) else float("nan")


def endpoint_table(records: np.ndarray, routes: list[str], window: tuple[float, float]) -> list:
    """Per route: count, rate, p50, p99, server errors (5xx and transport), other refusals."""
    t0, t1 = window
    inside = records[(records[:, 3] >= t0) & (records[:, 3] < t1)]
    rows = []
    for index, route in enumerate(routes):
        mine = inside[inside[:, 0] == index]
        if not len(mine):
            continue
        status = mine[:, 1]
        failed = (status == 0) | (status >= 500)
        refused = (status >= 400) & (status < 500)
        rows.append(
            {
                "route": route,
                "requests": len(mine),
                "per_s": len(mine) / (t1 - t0),
                "p50_ms": _pct(mine[:, 2], 50),
                "p99_ms": _pct(mine[:, 2], 99),
                "errors": int(failed.sum()),
                "error_rate": float(failed.mean()),
                "refused_4xx": int(refused.sum()),
                "statuses": dict(Counter(int(s) for s in status)),
            }
        )
    return sorted(rows, key=lambda r: -r["requests"])


def check_invariants(database_url: str, acknowledged: dict[str, int]) -> dict[str, Any]:
    """What the database holds against what the bots were told; raises nothing, reports all."""
    from backend.db.session import Database

    db = Database(database_url)
    q = {
        "people_labels": "SELECT count(*) FROM labels WHERE person_id IS NOT NULL",
        "people_ledger_rows": "SELECT count(*) FROM cost_ledger WHERE person_id IS NOT NULL",
        "people_ledger_labels": (
            "SELECT coalesce(sum(labels), 0) FROM cost_ledger WHERE person_id IS NOT NULL"
        ),
        "people_ledger_cost": (
            "SELECT coalesce(sum(amount), 0) FROM cost_ledger WHERE person_id IS NOT NULL"
        ),
        "submitted_assignments": "SELECT count(*) FROM assignments WHERE status = 'submitted'",
        "worker_labels": "SELECT count(*) FROM labels WHERE person_id IS NULL",
        "worker_ledger_labels": (
            "SELECT coalesce(sum(labels), 0) FROM cost_ledger WHERE person_id IS NULL"
        ),
        "duplicate_frame_tier": (
            "SELECT count(*) FROM (SELECT frame_id, tier FROM labels"
            " GROUP BY frame_id, tier HAVING count(*) > 1) d"
        ),
        "labels_without_charge": (
            "SELECT count(*) FROM labels l LEFT JOIN cost_ledger c ON c.id = l.ledger_entry_id"
            " WHERE c.id IS NULL"
        ),
        "charges_per_assignment_above_1": (
            "SELECT count(*) FROM (SELECT assignment_id FROM cost_ledger"
            " WHERE assignment_id IS NOT NULL GROUP BY assignment_id HAVING count(*) > 1) d"
        ),
    }
    try:
        with db.engine.connect() as conn:
            found = {k: conn.exec_driver_sql(sql).scalar() for k, sql in q.items()}
            jobs = conn.exec_driver_sql(
                "SELECT kind, status, count(*), coalesce(sum(attempts), 0) FROM jobs"
                " GROUP BY kind, status ORDER BY kind, status"
            ).all()
    finally:
        db.dispose()
    found["people_ledger_cost"] = float(found["people_ledger_cost"])
    checks = {
        "acknowledged labels = people's labels stored": (
            acknowledged["labels"] == found["people_labels"]
        ),
        "people's labels stored = labels their ledger rows charge": (
            found["people_labels"] == found["people_ledger_labels"]
        ),
        "acknowledged submissions = people's ledger rows = submitted assignments": (
            acknowledged["assignments"]
            == found["people_ledger_rows"]
            == found["submitted_assignments"]
        ),
        "acknowledged cost = people's ledger cost": math.isclose(
            acknowledged["cost"], found["people_ledger_cost"], rel_tol=1e-9, abs_tol=1e-6
        ),
        "workers' labels stored = labels charged": (
            found["worker_labels"] == found["worker_ledger_labels"]
        ),
        "no frame labelled twice by a tier": found["duplicate_frame_tier"] == 0,
        "every label's charge exists": found["labels_without_charge"] == 0,
        "no assignment charged twice": found["charges_per_assignment_above_1"] == 0,
    }
    return {
        "found": found,
        "acknowledged": acknowledged,
        "checks": checks,
        "jobs": [list(map(str, j)) for j in jobs],
    }


# ---- the soak -------------------------------------------------------------------------------


def soak(args: argparse.Namespace) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix="ladder-soak-"))
    pg_name = f"ladder_soak_{os.getpid()}"
    database_url = pg_database(pg_name)
    env = {"LADDER_TRUSTED_PROXIES": "127.0.0.1"}
    if not args.cheap_hashes:  # the servers hash as deployed (Settings' argon2 defaults)
        env.update(
            LADDER_ARGON2_TIME_COST="3",
            LADDER_ARGON2_MEMORY_KIB="65536",
            LADDER_ARGON2_PARALLELISM="4",
        )
    system = LocalSystem(work / "data", database_url, env=env)
    ctx = mp.get_context("spawn")
    stop, go = ctx.Event(), ctx.Event()
    procs: list = []
    try:
        say(f"preparing: {args.bots} crowd accounts, {args.seed_rollouts} seeded roll-outs ...")
        system.prepare(bots={"crowd": args.bots})  # cheap hashes for the bots' own accounts
        queue = SeededQueue(database_url, work / "data" / "frames")
        queue.add(args.seed_rollouts - 1)

        urls = []
        for i in range(args.servers):
            port = free_port()
            server = system.spawn(
                f"server-{i + 1}", ["serve", "--port", str(port), "--log-level", "warning"]
            )
            url = f"http://127.0.0.1:{port}"
            if not wait_until_healthy(url, timeout=120, process=server):
                raise RuntimeError(
                    f"server {i + 1} did not start: {system.log_tail(f'server-{i + 1}')}"
                )
            urls.append(url)
        system.port = int(urls[0].rsplit(":", 1)[1])
        admin = system.admin()
        response = admin.post(f"{API}/runs", json=LIVE_RUN)
        response.raise_for_status()
        live_run = response.json()["id"]
        for i in range(args.workers):
            system.start_worker(f"worker-{i + 1}")

        names = [f"crowd-bot-{i + 1}" for i in range(args.bots)]
        run_ids = [live_run if i < args.live_bots else queue.run_id for i in range(args.bots)]
        ready, results = ctx.Queue(), ctx.Queue()
        chunks = [list(range(p, args.bots, args.processes)) for p in range(args.processes)]
        for chunk in (c for c in chunks if c):
            p = ctx.Process(
                target=_bot_process,
                args=(
                    urls,
                    [names[i] for i in chunk],
                    [run_ids[i] for i in chunk],
                    args.pace,
                    go,
                    stop,
                    ready,
                    results,
                ),
            )
            p.start()
            procs.append(p)
        say(f"{args.bots} bots signing in on {len(urls)} servers ...")
        failed_sign_ins = sum(ready.get(timeout=600) for _ in procs)

        duration = args.minutes * 60.0
        t_start = time.time() + 1.0
        flood = (t_start + duration / 3, t_start + 2 * duration / 3)
        flood_results = ctx.Queue()
        flooder = None
        if args.flood_clients:
            flooder = ctx.Process(
                target=_flood_process, args=(urls, args.flood_clients, *flood, flood_results)
            )
            flooder.start()
        while time.time() < t_start:
            time.sleep(0.01)
        go.set()
        say(
            f"labelling for {args.minutes:g} min from {time.strftime('%H:%M:%S')}; login flood "
            f"({args.flood_clients} clients) from +{duration / 3:.0f} s"
            f" to +{2 * duration / 3:.0f} s"
        )
        t_end = t_start + duration
        next_report = t_start + 30
        while time.time() < t_end:
            if queue.open_tasks() < args.refill_below:
                queue.add(args.refill)
            if time.time() >= next_report:
                say(progress(database_url, t_start, live_run))
                next_report += 30
            time.sleep(2.0)
        stop.set()
        outs = [results.get(timeout=300) for _ in procs]
        t_stopped = time.time()
        for p in procs:
            p.join(60)
        flood_records = flood_results.get(timeout=300) if flooder else np.zeros((0, 3))
        if flooder:
            flooder.join(60)
        run = admin.get(f"{API}/runs/{live_run}").json()
        rounds = admin.get(f"{API}/runs/{live_run}/rounds").json()
        for i in range(args.workers):
            system.stop(f"worker-{i + 1}")
        for i in range(args.servers):
            system.stop(f"server-{i + 1}")

        routes = sorted({r for o in outs for r in o["routes"].values()})
        records = np.concatenate(
            [_reindex(o["records"], o["routes"], routes) for o in outs] or [np.zeros((0, 4))]
        )
        stats = [s for o in outs for s in o["stats"]]
        acknowledged = {
            "labels": sum(s["labels"] for s in stats),
            "assignments": sum(s["assignments"] for s in stats),
            "cost": sum(s["cost"] for s in stats),
        }
        invariants = check_invariants(database_url, acknowledged)
        windows = {
            "whole run": (t_start, t_stopped),
            "the first 30 s (every bot asking at once)": (t_start, t_start + 30),
            "before the flood": (t_start, flood[0]),
            "during the flood": flood,
            "after the flood": (flood[1], t_stopped),
        }
        return {
            "size": {
                "bots": args.bots,
                "live_bots": args.live_bots,
                "pace": args.pace,
                "minutes": args.minutes,
                "servers": args.servers,
                "workers": args.workers,
                "bot_processes": args.processes,
                "flood_clients": args.flood_clients,
                "argon2": "cheap" if args.cheap_hashes else "default (t=3, 64 MiB, p=4)",
                "cpus": os.cpu_count(),
            },
            "failed_sign_ins": failed_sign_ins,
            "seconds": t_stopped - t_start,
            "endpoints": {name: endpoint_table(records, routes, w) for name, w in windows.items()},
            "flood": flood_summary(flood_records, flood),
            "bots": {
                "conflicts": sum(s["conflicts"] for s in stats),
                "retried": sum(s["retried"] for s in stats),
                "unseen_frames": sum(s["unseen"] for s in stats),
                "problems": [p for o in outs for p in o["problems"]][:20],
                "problem_count": sum(len(o["problems"]) for o in outs),
                "threads_still_running": sum(o["alive"] for o in outs),
            },
            "live_run": {
                "status": run["status"],
                "tier": run["current_tier"],
                "round": run["round"],
                "rounds": len(rounds.get("rounds", [])),
            },
            "invariants": invariants,
            "load_average": os.getloadavg(),
        }
    finally:
        stop.set()
        go.set()
        for p in procs:
            p.join(5)
            if p.is_alive():
                p.kill()
        system.close()
        drop_pg_database(pg_name)
        shutil.rmtree(work, ignore_errors=True)


def _reindex(records: np.ndarray, local: dict[int, str], routes: list[str]) -> np.ndarray:
    out = records.copy()
    for i, route in local.items():
        out[records[:, 0] == i, 0] = routes.index(route)
    return out


def flood_summary(records: np.ndarray, window: tuple[float, float]) -> dict[str, Any]:
    seconds = window[1] - window[0]
    return {
        "attempts": len(records),
        "per_s": len(records) / seconds if seconds else 0.0,
        "p50_ms": _pct(records[:, 1], 50),
        "p99_ms": _pct(records[:, 1], 99),
        "statuses": dict(Counter(int(s) for s in records[:, 0])),
    }


def progress(database_url: str, t_start: float, live_run: int) -> str:
    with psycopg.connect(database_url.replace("+psycopg", "")) as conn:
        labels = conn.execute("SELECT count(*) FROM labels WHERE person_id IS NOT NULL").fetchone()
        jobs = conn.execute("SELECT count(*) FROM jobs WHERE status = 'done'").fetchone()
        run = conn.execute("SELECT status, current_tier FROM runs WHERE id = %s", (live_run,))
        status = run.fetchone()
    elapsed = time.time() - t_start
    return (
        f"+{elapsed:.0f} s: {labels[0]} people's labels ({labels[0] / elapsed:.0f}/s), "
        f"{jobs[0]} jobs done, live run {status[0]} ({status[1]}), load {os.getloadavg()[0]:.1f}"
    )


def say(message: str) -> None:
    print(f"[soak {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def print_report(r: dict[str, Any]) -> None:
    size = r["size"]
    print(
        f"\nsoak: {size['bots']} bots at pace {size.get('pace', 'fast')} "
        f"({size['live_bots']} on the live run) for "
        f"{r['seconds'] / 60:.1f} min, {size['servers']} servers, {size['workers']} workers, "
        f"{size['flood_clients']} flood clients, argon2 {size['argon2']}, "
        f"{size['cpus']} CPUs (shared), PostgreSQL"
    )
    inv = r["invariants"]
    ack, found = inv["acknowledged"], inv["found"]
    seconds = r["seconds"]
    print(
        f"throughput: {ack['assignments'] / seconds:.2f} submissions/s, "
        f"{ack['labels'] / seconds:.0f} labels/s ({ack['assignments']} submissions, "
        f"{ack['labels']} labels acknowledged); requests "
        f"{sum(e['requests'] for e in r['endpoints']['whole run']) / seconds:.0f}/s"
    )
    for window, rows in r["endpoints"].items():
        print(f"\n{window}:")
        print(
            f"  {'endpoint':34} {'requests':>9} {'/s':>7} {'p50 ms':>8} {'p99 ms':>8}"
            f" {'errors':>7} {'4xx':>6}"
        )
        for e in rows:
            print(
                f"  {e['route']:34} {e['requests']:>9} {e['per_s']:>7.1f} {e['p50_ms']:>8.1f} "
                f"{e['p99_ms']:>8.1f} {e['error_rate']:>7.2%} {e['refused_4xx']:>6}"
            )
    during = r["endpoints"]["during the flood"]
    worst = max(during, key=lambda e: e["p99_ms"], default=None)
    if worst:
        verdict = "met" if worst["p99_ms"] <= P99_TARGET_MS else "NOT met"
        print(
            f"\nduring the flood the slowest endpoint's p99: {worst['route']} "
            f"{worst['p99_ms']:.0f} ms (target <= {P99_TARGET_MS:.0f} ms: {verdict})"
        )
    f = r["flood"]
    print(
        f"login flood: {f['attempts']} attempts, {f['per_s']:.1f}/s, p50 {f['p50_ms']:.0f} ms, "
        f"p99 {f['p99_ms']:.0f} ms, answers {f['statuses']}"
    )
    b = r["bots"]
    print(
        f"bots: {r['failed_sign_ins']} failed sign-ins, {b['conflicts']} conflicts (409), "
        f"{b['retried']} retried requests, {b['problem_count']} errors, "
        f"{b['unseen_frames']} frames without a world (seeded queue)"
    )
    for p in b["problems"][:5]:
        print(f"  {p}")
    live = r["live_run"]
    print(f"live run: {live['status']} at {live['tier']}, {live['rounds']} rounds")
    print("jobs (kind, status, count, attempts): " + "; ".join(" ".join(j) for j in inv["jobs"]))
    print("\ninvariants:")
    for name, ok in inv["checks"].items():
        print(f"  {'ok  ' if ok else 'FAIL'} {name}")
    print(f"  (found: {found}; acknowledged: {ack})")
    print(f"load average at the end: {r['load_average']}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bots", type=int, default=100)
    parser.add_argument(
        "--pace",
        choices=PACES,
        default="fast",
        help="the bots' pace: fast labels flat out; human waits like a person between frames",
    )
    parser.add_argument("--live-bots", type=int, default=4, help="bots on the live run")
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--servers", type=int, default=2, help="`ladder serve` processes")
    parser.add_argument("--workers", type=int, default=2, help="`ladder worker` processes")
    parser.add_argument("--processes", type=int, default=4, help="bot client processes")
    parser.add_argument("--flood-clients", type=int, default=20)
    parser.add_argument("--seed-rollouts", type=int, default=1000)
    parser.add_argument("--refill-below", type=int, default=400)
    parser.add_argument("--refill", type=int, default=1000)
    parser.add_argument("--cheap-hashes", action="store_true", help="argon2 at its lowest cost")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args()
    if not 0 <= args.live_bots <= args.bots:
        parser.error("--live-bots must be between 0 and --bots")
    report = soak(args)
    print_report(report)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1, default=str))
    return 0 if all(report["invariants"]["checks"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
