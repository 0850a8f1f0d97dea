"""Benchmark of the API server: labelling throughput and latency, frames, and the bare-GET ceiling.

One uvicorn process (`ladder serve`) per backend (SQLite, PostgreSQL). 32 concurrent clients,
spread over several client processes (aiohttp; each process reports its CPU time), each with
its own account and connection, loop: take an assignment (POST /assignments), submit its 100
labels. Two labelling phases on the same server:

- paced: together the clients start --rate take + submit cycles per second, evenly staggered,
  whatever the server's answers took (an open loop: latency at that offered load, not hidden by
  clients slowing down; a cycle that starts late shows in "start behind schedule");
- flat out: back to back until the queue is empty (a closed loop: the most it sustains; each
  client's latency is then mostly its wait behind the other 31).

In the same run, on the same server: a bare GET (/api/v1/health, no database, no auth) as the
ceiling, and frames (GET /frames/{id}.png with a bearer token) -- with the Python generator and
with wrk (C) when it is installed (`apt-get install -y wrk`).

    .venv/bin/python benchmarks/api.py                      # both backends
    .venv/bin/python benchmarks/api.py --backends sqlite --rollouts-per-client 10

Targets (issue 4): >= 150 submissions/s (15,000 labels/s) on SQLite with p99 <= 100 ms;
frames >= 2,000/s. Benchmarks are noisy on a shared machine: compare rows of one run.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import multiprocessing as mp
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import aiohttp
import httpx
import psycopg

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend import health  # noqa: E402
from backend.db.frames import FrameStore  # noqa: E402
from backend.db.migrate import upgrade  # noqa: E402
from backend.db.models import Frame, LabelTask, Rollout  # noqa: E402
from backend.db.people import create_person  # noqa: E402
from backend.db.rollouts import create_rollout, frames_of, random_frames  # noqa: E402
from backend.db.runs import create_run  # noqa: E402
from backend.db.schemas import RunCreate  # noqa: E402
from backend.db.session import Database  # noqa: E402
from backend.settings import Settings  # noqa: E402
from backend.sim.limits import T  # noqa: E402

PASSWORD = "benchmark password"
PG_ADMIN = os.environ.get("LADDER_BENCH_PG_ADMIN", "postgresql://postgres@127.0.0.1:5432/test")


@dataclass
class Result:
    backend: str
    workload: str
    generator: str
    requests_per_s: float
    p50_ms: float
    p99_ms: float
    submissions_per_s: float | None = None
    labels_per_s: float | None = None
    extra: dict = field(default_factory=dict)


def prepare(db: Database, settings: Settings, n_rollouts: int, n_clients: int) -> list[int]:
    """A run with n_rollouts crowd roll-outs queued and n_clients crowd accounts; frame ids."""
    with db.session() as session:
        run = create_run(
            session, RunCreate(name="bench", tiers=[{"tier": "crowd", "demos": n_rollouts}])
        )
        first = create_rollout(
            session, run.id, 0, None, random_frames(), FrameStore(settings.frames_dir), tier="crowd"
        )
        template = [
            (f.t, f.image_key, f.state, f.policy_control) for f in frames_of(session, first.id)
        ]
        rollout_ids = [first.id]
        for _ in range(n_rollouts - 1):
            rollout = Rollout(run_id=run.id, round=0, tier="crowd", status="recorded")
            session.add(rollout)
            session.flush()
            rollout_ids.append(rollout.id)
            session.execute(
                Frame.__table__.insert(),
                [
                    {
                        "rollout_id": rollout.id,
                        "t": t,
                        "image_key": k,
                        "state": s,
                        "policy_control": c,
                    }
                    for t, k, s, c in template
                ],
            )
        session.execute(
            LabelTask.__table__.insert(),
            [
                {"run_id": run.id, "rollout_id": r, "tier": "crowd", "status": "open"}
                for r in rollout_ids
            ],
        )
        for i in range(n_clients):
            create_person(session, f"bench{i}", PASSWORD, "crowd", settings)
        create_person(session, "bench-admin", PASSWORD, "admin", settings)
        frame_ids = [f.id for f in frames_of(session, first.id)]
    return frame_ids


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def login(url: str, username: str) -> str:
    r = httpx.post(f"{url}/api/v1/auth/token", data={"username": username, "password": PASSWORD})
    r.raise_for_status()
    return r.json()["access_token"]


# ---- the Python load generator: several processes, asyncio clients in each --------------------
# aiohttp (C HTTP parser) rather than httpx: httpx cost ~9 ms of client CPU per take + submit,
# more than the server, on the same 2 cores. Each process reports its own CPU time, so the
# table shows what the generator took from the machine.

LABEL_CONTROL = "[0.05, 0.005, 0.0, 0.0]"  # every label the same, within the bounds


async def _cycle(session: aiohttp.ClientSession, headers: dict, out: dict) -> bool:
    """One take + submit of all its labels; False when there is no work left."""
    t0 = time.perf_counter()
    async with session.post("/api/v1/assignments", headers=headers) as r:
        status = r.status
        a = await r.json() if status == 201 else None
    t1 = time.perf_counter()
    if status == 204:
        return False
    if a is None:
        out["errors"].append(status)
        return True
    out["claim"].append(t1 - t0)
    labels = ", ".join(
        f'{{"frame_id": {f["frame_id"]}, "control": {LABEL_CONTROL}}}' for f in a["frames"]
    )
    body = f'{{"labels": [{labels}]}}'.encode()
    t2 = time.perf_counter()
    async with session.post(
        f"/api/v1/assignments/{a['assignment_id']}/labels",
        data=body,
        headers={**headers, "Content-Type": "application/json"},
    ) as s:
        status = s.status
        answer = await s.json() if status == 201 else None
    t3 = time.perf_counter()
    if answer is None:
        out["errors"].append(status)
        return True
    out["submit"].append(t3 - t2)
    out["labels"] += answer["labels"]
    return True


async def _labeller(
    session: aiohttp.ClientSession,
    token: str,
    out: dict,
    interval: float | None,
    offset: float,
    cycles: int | None,
) -> None:
    """Closed loop (interval None): cycles back to back. Paced: a cycle every `interval` s from
    `offset` on, whatever the last one took (open loop: a slow server does not slow the
    offered load); how late each cycle starts is kept, so waiting hidden in the schedule shows."""
    headers = {"Authorization": f"Bearer {token}"}
    start = time.perf_counter() + offset
    k = 0
    while cycles is None or k < cycles:
        if interval is not None:
            due = start + k * interval
            delay = due - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            out["late"].append(max(0.0, -delay))
        k += 1
        if not await _cycle(session, headers, out):
            return


async def _getter(
    session: aiohttp.ClientSession, paths: list[str], headers: dict, deadline: float, out: dict
) -> None:
    i = 0
    while time.perf_counter() < deadline:
        t0 = time.perf_counter()
        async with session.get(paths[i % len(paths)], headers=headers) as r:
            await r.read()
            status = r.status
        out["get"].append(time.perf_counter() - t0)
        if status != 200:
            out["errors"].append(status)
        i += 1


def _client_process(
    kind: str, url: str, tokens: list[str], arg, queue: mp.Queue, start: mp.Queue
) -> None:
    async def main() -> dict:
        out = {"claim": [], "submit": [], "get": [], "late": [], "errors": [], "labels": 0}
        connector = aiohttp.TCPConnector(limit=len(tokens))
        timeout = aiohttp.ClientTimeout(total=60)
        async with aiohttp.ClientSession(url, connector=connector, timeout=timeout) as session:

            async def connect() -> None:
                async with session.get("/api/v1/health") as r:
                    await r.read()

            # One connection per client, opened before the clock starts.
            await asyncio.gather(*(connect() for _ in tokens))
            queue.put("ready")
            start_at = start.get()
            while time.time() < start_at:
                await asyncio.sleep(0.001)
            cpu0 = time.process_time()
            t0 = time.perf_counter()
            if kind == "label":
                interval, offsets, cycles = arg
                await asyncio.gather(
                    *(
                        _labeller(session, t, out, interval, o, cycles)
                        for t, o in zip(tokens, offsets, strict=True)
                    )
                )
            else:
                paths, duration = arg
                deadline = time.perf_counter() + duration
                headers = {"Authorization": f"Bearer {tokens[0]}"} if tokens[0] else {}
                await asyncio.gather(
                    *(_getter(session, paths, headers, deadline, out) for _ in tokens)
                )
            out["wall"] = time.perf_counter() - t0
            out["cpu"] = time.process_time() - cpu0
        return out

    queue.put(asyncio.run(main()))


def run_python_load(
    kind: str,
    url: str,
    tokens: list[str],
    processes: int,
    arg=None,
    rate: float | None = None,
    cycles: int | None = None,
) -> dict:
    """Split `tokens` (one per concurrent client) over `processes`; start them together.

    kind "label": each client takes and submits until there is no work (or `cycles` times);
    with `rate` (cycles per second, all clients together) each client starts a cycle every
    len(tokens) / rate seconds, the clients evenly staggered.
    """
    ctx = mp.get_context("fork")
    results: mp.Queue = ctx.Queue()
    start: mp.Queue = ctx.Queue()
    n = len(tokens)
    chunks = [list(range(i, n, processes)) for i in range(processes)]

    def arg_for(chunk: list[int]):
        if kind != "label":
            return arg
        if rate is None:
            return None, [0.0] * len(chunk), cycles
        return n / rate, [i / rate for i in chunk], cycles

    procs = [
        ctx.Process(
            target=_client_process,
            args=(kind, url, [tokens[i] for i in c], arg_for(c), results, start),
        )
        for c in chunks
        if c
    ]
    for p in procs:
        p.start()
    for _ in procs:
        assert results.get(timeout=120) == "ready"
    start_at = time.time() + 0.3
    for _ in procs:
        start.put(start_at)
    outs = [results.get(timeout=600) for _ in procs]
    for p in procs:
        p.join()
    merged = {
        k: [x for o in outs for x in o[k]] for k in ("claim", "submit", "get", "late", "errors")
    }
    merged["labels"] = sum(o["labels"] for o in outs)
    merged["wall"] = max(o["wall"] for o in outs)
    merged["cpu"] = sum(o["cpu"] for o in outs)
    return merged


def _stall_probe(stop, queue: mp.Queue) -> None:
    """Sleep 5 ms at a time and keep how late each wake-up is: what the machine (a shared VM)
    does to any process, the server's included, apart from this benchmark's own load."""
    late = []
    while not stop.is_set():
        t0 = time.perf_counter()
        time.sleep(0.005)
        late.append(time.perf_counter() - t0 - 0.005)
    queue.put(late)


class StallProbe:
    def __enter__(self) -> StallProbe:
        ctx = mp.get_context("fork")
        self._stop, self._queue = ctx.Event(), ctx.Queue()
        self._process = ctx.Process(target=_stall_probe, args=(self._stop, self._queue))
        self._process.start()
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self.late = self._queue.get(timeout=60)
        self.seconds = time.perf_counter() - self._t0
        self._process.join()

    def summary(self) -> dict:
        stalls = [x for x in self.late if x > 0.02]
        return {
            "stalls_per_s": len(stalls) / self.seconds,
            "stall_max_ms": 1000 * max(self.late, default=0.0),
            "stall_p99_ms": _ms(self.late, 99),
        }


def _ms(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    if len(values) == 1:
        return values[0] * 1000
    return statistics.quantiles(values, n=100, method="inclusive")[int(q) - 1] * 1000


# ---- wrk --------------------------------------------------------------------------------------


def run_wrk(
    url: str, paths: list[str], token: str | None, duration: int, connections: int
) -> tuple[float, float, float] | None:
    if shutil.which("wrk") is None:
        return None
    with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as script:
        script.write(
            "local paths = {" + ",".join(f'"{p}"' for p in paths) + "}\nlocal i = 0\n"
            "request = function()\n  i = i % #paths + 1\n"
            "  return wrk.format('GET', paths[i])\nend\n"
        )
    command = ["wrk", "-t2", f"-c{connections}", f"-d{duration}s", "--latency", "-s", script.name]
    if token:
        command += ["-H", f"Authorization: Bearer {token}"]
    out = subprocess.run(
        [*command, url], capture_output=True, text=True, timeout=duration + 60
    ).stdout
    os.unlink(script.name)
    rate = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))

    def pct(p: str) -> float:
        value, unit = re.search(rf"^\s+{p}%\s+([\d.]+)(us|ms|s)", out, re.M).groups()
        return float(value) * {"us": 0.001, "ms": 1.0, "s": 1000.0}[unit]

    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    if non2xx:
        raise RuntimeError(f"wrk saw {non2xx.group(1)} failed responses:\n{out}")
    return rate, pct("50"), pct("99")


# ---- the labelling workload -------------------------------------------------------------------


def _label_phase(
    backend: str, pid: int, base: str, tokens: list[str], args, paced_cycles: int | None
) -> tuple[Result, dict]:
    """Labelling: paced at args.rate for paced_cycles cycles per client, or flat out (None)."""
    rate = args.rate if paced_cycles is not None else None
    cpu0 = cpu_seconds(pid)
    with StallProbe() as probe:
        out = run_python_load("label", base, tokens, args.processes, rate=rate, cycles=paced_cycles)
    server_cpu = cpu_seconds(pid) - cpu0
    submissions = len(out["submit"])
    if out["errors"]:
        raise RuntimeError(f"failed requests: statuses {out['errors'][:10]}")
    extra = {
        "claim_p50": _ms(out["claim"], 50),
        "claim_p99": _ms(out["claim"], 99),
        "submissions": submissions,
        "server_cpu_ms": 1000 * server_cpu / max(submissions, 1),
        "client_cpu_ms": 1000 * out["cpu"] / max(submissions, 1),
        "wall": out["wall"],
        **probe.summary(),
    }
    if rate is not None:
        extra["late_p99"] = _ms(out["late"], 99)
    workload = f"paced {rate:g}/s" if rate is not None else "flat out"
    result = Result(
        backend,
        f"take + submit, {workload}",
        f"python x{args.processes}",
        (submissions + len(out["claim"])) / out["wall"],
        _ms(out["submit"], 50),
        _ms(out["submit"], 99),
        submissions_per_s=submissions / out["wall"],
        labels_per_s=out["labels"] / out["wall"],
        extra=extra,
    )
    return result, out


# ---- one backend ------------------------------------------------------------------------------


def bench_backend(backend: str, args: argparse.Namespace, port: int) -> list[Result]:
    work = Path(tempfile.mkdtemp(prefix=f"ladder-bench-{backend}-"))
    pg_name = f"ladder_bench_{os.getpid()}"
    if backend == "sqlite":
        url = f"sqlite:///{work / 'ladder.db'}"
    else:
        with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{pg_name}" WITH (FORCE)')
            conn.execute(f'CREATE DATABASE "{pg_name}"')
        url = f"postgresql+psycopg://{PG_ADMIN.split('://', 1)[1].rsplit('/', 1)[0]}/{pg_name}"
    settings = Settings(data_dir=work / "data", database_url=url, secret_key="bench-" + "k" * 40)
    results: list[Result] = []
    server = None
    try:
        upgrade(url)
        db = Database(url)
        paced_cycles = math.ceil(args.rate * args.paced_duration / args.clients)
        n_rollouts = args.clients * (args.rollouts_per_client + (paced_cycles if args.rate else 0))
        print(f"[{backend}] preparing {n_rollouts} roll-outs of {T} frames ...", file=sys.stderr)
        frame_ids = prepare(db, settings, n_rollouts, args.clients)
        db.dispose()
        server = health.start_server(health.server_env(settings), port)
        base = f"http://127.0.0.1:{port}"
        tokens = [login(base, f"bench{i}") for i in range(args.clients)]
        frame_paths = [f"/api/v1/frames/{f}.png" for f in frame_ids]

        # Ceiling first, then frames, then the labelling workload, all on this one server.
        print(f"[{backend}] bare GET and frames ...", file=sys.stderr)
        for workload, paths, token in (
            ("bare GET /health", ["/api/v1/health"], None),
            ("GET frame PNG", frame_paths, tokens[0]),
        ):
            cpu0 = cpu_seconds(server.pid)
            out = run_python_load(
                "get", base, [token] * args.clients, args.processes, (paths, args.duration)
            )
            cpu = 1000 * (cpu_seconds(server.pid) - cpu0) / max(len(out["get"]), 1)
            results.append(
                Result(
                    backend,
                    workload,
                    f"python x{args.processes}",
                    len(out["get"]) / out["wall"],
                    _ms(out["get"], 50),
                    _ms(out["get"], 99),
                    extra={
                        "errors": len(out["errors"]),
                        "server_cpu_ms": cpu,
                        "client_cpu_ms": 1000 * out["cpu"] / max(len(out["get"]), 1),
                    },
                )
            )
            cpu0 = cpu_seconds(server.pid)
            wrk = run_wrk(base, paths, token, args.duration, args.clients)
            if wrk:
                cpu = 1000 * (cpu_seconds(server.pid) - cpu0) / (wrk[0] * args.duration)
                results.append(Result(backend, workload, "wrk", *wrk, extra={"server_cpu_ms": cpu}))

        # Paced first (it leaves the rest of the queue), then closed loop until the queue is empty.
        submitted = 0
        if args.rate:
            print(f"[{backend}] {args.clients} clients paced at {args.rate}/s ...", file=sys.stderr)
            result, out = _label_phase(backend, server.pid, base, tokens, args, paced_cycles)
            results.append(result)
            submitted += len(out["submit"])
        print(f"[{backend}] {args.clients} clients labelling flat out ...", file=sys.stderr)
        result, out = _label_phase(backend, server.pid, base, tokens, args, None)
        results.append(result)
        submitted += len(out["submit"])
        if submitted != n_rollouts:
            raise RuntimeError(f"{submitted} of {n_rollouts} submissions succeeded")
        check = Database(url)
        with check.engine.connect() as conn:
            labels = conn.exec_driver_sql("SELECT count(*) FROM labels").scalar()
            charges = conn.exec_driver_sql("SELECT count(*) FROM cost_ledger").scalar()
        check.dispose()
        if (labels, charges) != (n_rollouts * T, n_rollouts):
            raise RuntimeError(
                f"stored {labels} labels and {charges} charges for {n_rollouts} roll-outs"
            )
    finally:
        if server is not None:
            server.terminate()
            server.wait(timeout=30)
        if backend == "postgres":
            with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
                conn.execute(f'DROP DATABASE IF EXISTS "{pg_name}" WITH (FORCE)')
        shutil.rmtree(work, ignore_errors=True)
    return results


COLUMNS = (
    ("backend", 9),
    ("workload", 30),
    ("generator", 10),
    ("req/s", 8),
    ("subm/s", 7),
    ("labels/s", 9),
    ("p50 ms", 7),
    ("p99 ms", 7),
    ("srv CPU ms", 10),
    ("gen CPU ms", 10),
)


def _row(*cells: str) -> str:
    return " ".join(
        f"{c:<{w}}" if i < 3 else f"{c:>{w}}"
        for i, (c, (_, w)) in enumerate(zip(cells, COLUMNS, strict=True))
    )


def print_table(results: list[Result]) -> None:
    header = _row(*(name for name, _ in COLUMNS))
    print(header)
    print("-" * len(header))
    for r in results:
        sub = f"{r.submissions_per_s:.0f}" if r.submissions_per_s is not None else ""
        lab = f"{r.labels_per_s:.0f}" if r.labels_per_s is not None else ""
        rate = f"{r.requests_per_s:.0f}"
        print(
            _row(
                r.backend,
                r.workload,
                r.generator,
                rate,
                sub,
                lab,
                f"{r.p50_ms:.1f}",
                f"{r.p99_ms:.1f}",
                *(
                    f"{r.extra[k]:.2f}" if k in r.extra else ""
                    for k in ("server_cpu_ms", "client_cpu_ms")
                ),
            )
        )
        if "claim_p50" in r.extra:
            p50, p99 = r.extra["claim_p50"], r.extra["claim_p99"]
            print(_row("", "  take", "", "", "", "", f"{p50:.1f}", f"{p99:.1f}", "", ""))
        if "late_p99" in r.extra:
            late = f"{r.extra['late_p99']:.1f}"
            print(_row("", "  start behind schedule", "", "", "", "", "", late, "", ""))
        if "stalls_per_s" in r.extra:
            x = r.extra
            print(
                _row("", f"  probe: {x['stalls_per_s']:.1f} stalls/s > 20 ms", "", "", "", "",
                     "", f"{x['stall_p99_ms']:.1f}", "", "")
            )  # fmt: skip
    print(
        "p50/p99: the submit's latency (labelling rows; `take` the assignment's). srv / gen CPU "
        "ms: CPU time of the server process / of all load-generator processes per request (per "
        "take + submit on labelling rows); 1000 / srv CPU ms is the rate one dedicated core "
        "would sustain. probe: a process that sleeps 5 ms at a time, how late it wakes (p99, ms)"
        " and how often by more than 20 ms: stalls of the machine itself, which any p99 here "
        "includes."
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", default="sqlite,postgres")
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--rollouts-per-client", type=int, default=15)
    parser.add_argument("--processes", type=int, default=4, help="client processes")
    parser.add_argument("--duration", type=int, default=6, help="seconds per GET measurement")
    parser.add_argument(
        "--rate", type=float, default=150, help="paced take + submit cycles/s (0: skip)"
    )
    parser.add_argument("--paced-duration", type=float, default=5, help="seconds paced")
    parser.add_argument("--port", type=int, default=8765)
    args = parser.parse_args()
    results: list[Result] = []
    for backend in args.backends.split(","):
        results += bench_backend(backend.strip(), args, args.port)
    print()
    print(f"{args.clients} concurrent clients, one uvicorn process, {os.cpu_count()} CPUs (shared)")
    print_table(results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
