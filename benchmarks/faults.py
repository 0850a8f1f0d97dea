"""Fault drills (issue 12, build 3), each followed by an invariant check: nothing lost, nothing
twice, the run finishes.

    nice -n 10 .venv/bin/python benchmarks/faults.py              # every drill, full counts
    nice -n 10 .venv/bin/python benchmarks/faults.py --drills worker --worker-kills 20

- `server`: kill -9 the API server (`ladder serve`) at random moments while clients take and
  submit assignments flat out, restarting it on the same port; every client retries the same
  body until it gets an answer (201, or 200 for a body the server had already stored). Labels
  acknowledged = stored = charged, no assignment charged twice, every roll-out labelled.
- `worker`: kill -9 a `ladder worker` at random moments while it holds a job, N times, spread over
  every job kind (start_run, plan_round, rollout, label, train, evaluate) of several programmatic
  runs; a replacement starts at once. Every run done, each roll-out, label, charge, policy
  version and evaluation once.
- `postgres`: a PostgreSQL cluster of the drill's own (initdb, pg_ctl, a free port, a temporary
  folder) restarted (pg_ctl restart -m fast) N times in the middle of an online run with a server,
  two workers and crowd bots. The run finishes as it would have; the processes survive.
- `full`: the data folder (SQLite, frames, policies) on a size-limited tmpfs filled up while the
  worker stores roll-outs' frames and a client submits labels: the server answers 507 "storage
  full" (its /health says so), nothing acknowledged is lost, and once space is freed the run
  finishes. Needs root (mount); otherwise it says why and skips.

Each drill returns a dict of counts; the test suite (tests/system/test_faults.py) runs them with
small counts. Exit status 1 if an invariant fails.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend.sim.limits import T  # noqa: E402
from benchmarks.soak import SeededQueue, drop_pg_database, pg_database  # noqa: E402
from worker.local import BOT_PASSWORD, LocalSystem  # noqa: E402

API = "/api/v1"
KINDS = ("start_run", "plan_round", "rollout", "label", "train", "evaluate")
# A programmatic run small enough to finish in a minute or so on shared cores: 3 rounds of 2
# analytical roll-outs, a tiny network, one test configuration per evaluation.
TINY = {
    "min_iterations": 2,
    "max_iterations": 2,
    "batch_size": 16,
    "eval_configs": 1,
    "clutter": [0, 2],
}


class Skip(Exception):
    """The machine cannot run this drill (no initdb, no mount); the message says why."""


class InvariantBroken(AssertionError):
    """Something was lost or done twice; the message says what."""


def say(message: str) -> None:
    print(f"[faults {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def check(condition: bool, message: str) -> None:
    if not condition:
        raise InvariantBroken(message)


# ---- databases ---------------------------------------------------------------------------------


@contextlib.contextmanager
def shared_postgres() -> Iterator[str]:
    """A fresh database on the machine's PostgreSQL (LADDER_BENCH_PG_ADMIN), dropped after."""
    name = f"ladder_faults_{os.getpid()}_{random.randrange(10**6)}"
    try:
        url = pg_database(name)
    except Exception as exc:  # noqa: BLE001 - no PostgreSQL here: the drill cannot run
        raise Skip(f"no PostgreSQL at 127.0.0.1:5432 ({exc})") from None
    try:
        yield url
    finally:
        drop_pg_database(name)


def _pg_bin(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    candidates = sorted(Path("/usr/lib/postgresql").glob(f"*/bin/{name}"))
    return str(candidates[-1]) if candidates else None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class PostgresCluster:
    """A throw-away PostgreSQL cluster: initdb in a temporary folder, its own port and socket
    folder, started and stopped with pg_ctl (as the `postgres` user when run as root, which
    PostgreSQL refuses to run as)."""

    folder: Path
    port: int = field(default_factory=free_port)

    def __post_init__(self) -> None:
        self.initdb, self.pg_ctl = _pg_bin("initdb"), _pg_bin("pg_ctl")
        if not (self.initdb and self.pg_ctl):
            raise Skip("no initdb/pg_ctl on this machine (PostgreSQL server binaries)")
        self.user: str | None = None
        if os.geteuid() == 0:
            if shutil.which("runuser") is None:
                raise Skip("running as root without runuser: cannot start PostgreSQL")
            try:
                import pwd

                pwd.getpwnam("postgres")
            except KeyError:
                raise Skip("running as root and there is no postgres user") from None
            self.user = "postgres"
        self.data = self.folder / "pgdata"
        self.log = self.folder / "postgres.log"

    def _run(self, *args: str, timeout: float = 120) -> None:
        command = [*args]
        if self.user:
            command = ["runuser", "-u", self.user, "--", *command]
        result = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
        if result.returncode != 0:
            raise RuntimeError(
                f"{' '.join(args[:2])} failed: {result.stderr[-1500:]}{self._log_tail()}"
            )

    def _log_tail(self) -> str:
        try:
            return "\n" + self.log.read_text(errors="replace")[-1500:]
        except OSError:
            return ""

    def create(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        if self.user:
            shutil.chown(self.folder, self.user)
        self.folder.chmod(0o755)
        self._run(self.initdb, "-D", str(self.data), "-A", "trust", "-U", "postgres", "-E", "UTF8")
        self.start()
        import psycopg

        with psycopg.connect(self.admin_url, autocommit=True) as conn:
            conn.execute('CREATE DATABASE "ladder"')

    @property
    def options(self) -> str:
        return f"-p {self.port} -k {self.folder} -c listen_addresses=127.0.0.1 -c fsync=off"

    def start(self) -> None:
        self._run(self.pg_ctl, "-D", str(self.data), "-l", str(self.log), "-o", self.options,
                  "-w", "-t", "60", "start")  # fmt: skip

    def stop(self, mode: str = "fast") -> None:
        self._run(self.pg_ctl, "-D", str(self.data), "-m", mode, "-w", "-t", "60", "stop")

    @property
    def admin_url(self) -> str:
        return f"postgresql://postgres@127.0.0.1:{self.port}/postgres"

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/ladder"

    def destroy(self) -> None:
        with contextlib.suppress(Exception):
            self.stop("immediate")
        shutil.rmtree(self.folder, ignore_errors=True)


# ---- checks shared by the drills -------------------------------------------------------------


def scalar(database_url: str, sql: str, **params: Any) -> Any:
    """One value of one query (`:name` parameters), on a connection of its own."""
    from sqlalchemy import text

    from backend.db.session import Database

    db = Database(database_url)
    try:
        with db.engine.connect() as conn:
            return conn.execute(text(sql), params).scalar()
    finally:
        db.dispose()


def check_ledger(database_url: str) -> dict[str, int]:
    """Across the database: no frame labelled twice by a tier, every label charged by an entry
    that counts it, no assignment charged twice, labels stored = labels charged."""
    q = {
        "labels": "SELECT count(*) FROM labels",
        "charged": "SELECT coalesce(sum(labels), 0) FROM cost_ledger",
        "ledger_rows": "SELECT count(*) FROM cost_ledger",
        "duplicates": (
            "SELECT count(*) FROM (SELECT frame_id, tier FROM labels"
            " GROUP BY frame_id, tier HAVING count(*) > 1) d"
        ),
        "uncharged": (
            "SELECT count(*) FROM labels l LEFT JOIN cost_ledger c ON c.id = l.ledger_entry_id"
            " WHERE c.id IS NULL"
        ),
        "twice_charged": (
            "SELECT count(*) FROM (SELECT assignment_id FROM cost_ledger"
            " WHERE assignment_id IS NOT NULL GROUP BY assignment_id HAVING count(*) > 1) d"
        ),
        "miscounted_entries": (
            "SELECT count(*) FROM cost_ledger c WHERE c.labels <>"
            " (SELECT count(*) FROM labels l WHERE l.ledger_entry_id = c.id)"
        ),
    }
    found = {k: int(scalar(database_url, sql)) for k, sql in q.items()}
    check(found["duplicates"] == 0, f"{found['duplicates']} (frame, tier) labelled twice")
    check(found["uncharged"] == 0, f"{found['uncharged']} labels without their charge")
    check(found["twice_charged"] == 0, f"{found['twice_charged']} assignments charged twice")
    check(found["labels"] == found["charged"], f"labels stored {found} != labels charged")
    check(found["miscounted_entries"] == 0, f"{found['miscounted_entries']} ledger rows miscount")
    return found


def check_run_done(database_url: str, admin: httpx.Client, run_id: int, tiers: list[dict]) -> None:
    """The run is done with each tier's demonstrations used once: roll-outs, frames, labels,
    charges, policy versions and evaluations, each once; every job done, none dead."""
    run = admin.get(f"{API}/runs/{run_id}").json()
    check(run["status"] == "done", f"run {run_id} is {run['status']}: {run.get('error')}")
    demos = sum(t["demos"] for t in tiers)
    got = {
        "rollouts": scalar(
            database_url, "SELECT count(*) FROM rollouts WHERE run_id = :run", run=run_id
        ),
        "labelled": scalar(
            database_url,
            "SELECT count(*) FROM rollouts WHERE run_id = :run AND status = 'labelled'",
            run=run_id,
        ),
        "frames": scalar(
            database_url,
            "SELECT count(*) FROM frames f JOIN rollouts r ON r.id = f.rollout_id"
            " WHERE r.run_id = :run",
            run=run_id,
        ),
        "labels": scalar(
            database_url, "SELECT count(*) FROM labels WHERE run_id = :run", run=run_id
        ),
        "ledger": scalar(
            database_url, "SELECT count(*) FROM cost_ledger WHERE run_id = :run", run=run_id
        ),
        "versions": scalar(
            database_url, "SELECT count(*) FROM policy_versions WHERE run_id = :run", run=run_id
        ),
        "distinct_versions": scalar(
            database_url,
            "SELECT count(DISTINCT version) FROM policy_versions WHERE run_id = :run",
            run=run_id,
        ),
        "evaluations": scalar(
            database_url, "SELECT count(*) FROM evaluations WHERE run_id = :run", run=run_id
        ),
    }
    expected = {"rollouts": demos, "labelled": demos, "frames": demos * T, "labels": demos * T,
                "ledger": demos}  # fmt: skip
    for key, value in expected.items():
        check(got[key] == value, f"run {run_id}: {key} {got[key]}, expected {value} ({got})")
    check(got["versions"] == got["distinct_versions"], f"run {run_id}: a policy version twice")
    check(got["evaluations"] == got["versions"], f"run {run_id}: evaluations {got}")
    costs = admin.get(f"{API}/runs/{run_id}/costs").json()
    for tier in tiers:
        by = costs["by_tier"][tier["tier"]]
        check(by["demos"] == tier["demos"], f"run {run_id} {tier['tier']}: {by}")
    jobs = admin.get(f"{API}/jobs", params={"run_id": run_id}).json()
    statuses = Counter(j["status"] for j in jobs)
    check(set(statuses) == {"done"}, f"run {run_id}: jobs {dict(statuses)}")


def wait_for(condition: Any, timeout: float, what: str, every: float = 0.5) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(every)
    raise InvariantBroken(f"timed out after {timeout:.0f} s waiting for {what}")


def wait_runs_done(admin: httpx.Client, run_ids: list[int], timeout: float) -> None:
    def done() -> bool:
        statuses = [admin.get(f"{API}/runs/{r}").json() for r in run_ids]
        failed = [s for s in statuses if s["status"] == "failed"]
        check(not failed, f"runs failed: {[(s['id'], s.get('error')) for s in failed]}")
        return all(s["status"] == "done" for s in statuses)

    wait_for(done, timeout, f"runs {run_ids} to be done", every=1.0)


@contextlib.contextmanager
def local_system(database_url: str, folder: Path, **env: str) -> Iterator[LocalSystem]:
    system = LocalSystem(folder / "data", database_url, env=env)
    try:
        yield system
    finally:
        close(system)


def close(system: LocalSystem) -> None:
    """Stop every process the drill started (SIGTERM, then SIGKILL), and their process groups
    (each is started in a session of its own), so nothing outlives the drill."""
    system.close()
    for process in system.processes.values():
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(process.pid, signal.SIGKILL)


# ---- drill 1: kill -9 the server while clients submit ---------------------------------------


class Labeller(threading.Thread):
    """A REST client that takes assignments and submits all their labels, flat out, retrying
    every request (the same body) through refused connections and 5xx until it is answered."""

    CONTROL = [0.05, 0.005, 0.0, 0.0]

    def __init__(
        self,
        url: str,
        username: str,
        stop: threading.Event,
        *,
        wait: bool = False,
        impatient: bool = False,
    ):
        """wait: on 204 (no work now) ask again until stopped, instead of leaving. impatient:
        every other submission's first try times out after 10 ms and is retried."""
        super().__init__(daemon=True, name=username)
        self.url, self.username, self.stop, self.wait = url, username, stop, wait
        self.impatient = impatient
        self.acknowledged: dict[str, tuple[int, float]] = {}  # assignment -> (labels, cost)
        self.replayed = 0  # 200: the server had stored the body before it was killed
        self.retries = 0
        self.refusals: list[str] = []
        self.storage_full = 0  # 507 answers
        self.token: str | None = None

    def _send(
        self, method: str, path: str, first_timeout: float = 30.0, **kwargs: Any
    ) -> httpx.Response:
        timeout = first_timeout  # a short first try: given up on, and retried, mid-request
        while True:
            try:
                with httpx.Client(base_url=self.url, timeout=timeout) as client:
                    headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
                    response = client.request(method, path, headers=headers, **kwargs)
                if response.status_code == 507:
                    self.storage_full += 1
                if response.status_code < 500:
                    return response
            except httpx.TransportError:
                pass  # the server is down (the drill killed it): try the same body again
            timeout = 30.0
            self.retries += 1
            if self.stop.wait(0.2):
                raise httpx.TransportError("stopped")

    def run(self) -> None:
        try:
            response = self._send(
                "POST",
                f"{API}/auth/token",
                data={"username": self.username, "password": BOT_PASSWORD},
            )
            self.token = response.json()["access_token"]
            while not self.stop.is_set():
                response = self._send("POST", f"{API}/assignments")
                if response.status_code == 204:
                    if self.wait and not self.stop.wait(0.5):
                        continue  # the next round's roll-outs are on their way
                    return  # the queue is empty
                if response.status_code != 201:
                    self.refusals.append(f"take: {response.status_code} {response.text[:200]}")
                    return
                a = response.json()
                body = {"labels": [{"frame_id": f["frame_id"], "control": self.CONTROL}
                                   for f in a["frames"]]}  # fmt: skip
                # Every other submission's first try gives up after 10 ms (the server goes on
                # and stores it): the retry of the same body must get the same answer, as a 200.
                response = self._send(
                    "POST",
                    f"{API}/assignments/{a['assignment_id']}/labels",
                    first_timeout=0.01 if self.impatient and len(self.acknowledged) % 2 else 30.0,
                    json=body,
                )
                if response.status_code not in (200, 201):
                    self.refusals.append(f"submit: {response.status_code} {response.text[:200]}")
                    return
                answer = response.json()
                if response.status_code == 200:
                    self.replayed += 1
                self.acknowledged[a["assignment_id"]] = (answer["labels"], answer["cost"])
        except httpx.TransportError:
            return  # stopped


def drill_server_kills(kills: int, clients: int = 6, folder: Path | None = None) -> dict:
    """kill -9 the server `kills` times while `clients` labellers submit; see the module doc."""
    rollouts = max(30, kills * 8)
    with contextlib.ExitStack() as stack:
        folder = folder or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        url = stack.enter_context(shared_postgres())
        system = stack.enter_context(local_system(url, folder))
        system.prepare(bots={"crowd": clients})
        queue = SeededQueue(url, system.data_dir / "frames")
        queue.add(rollouts - 1)
        system.start_server(timeout=300)
        stop = threading.Event()
        labellers = [
            Labeller(system.url, f"crowd-bot-{i + 1}", stop, impatient=True) for i in range(clients)
        ]
        for labeller in labellers:
            labeller.start()
        rng = random.Random(kills)
        killed = 0

        def working() -> bool:
            return any(t.is_alive() for t in labellers)

        try:
            while killed < kills and working():
                # A random moment in the stream of submits, by its progress (not by the clock,
                # which a fast machine outruns): kill k after 20-70% of the k-th share is in.
                target = rollouts * (killed + rng.uniform(0.2, 0.7)) / kills
                while working() and sum(len(t.acknowledged) for t in labellers) < target:
                    time.sleep(0.005)
                if not working():
                    break
                system.stop("server", signal.SIGKILL)
                killed += 1
                say(f"server killed ({killed}/{kills}); restarting it")
                system.start_server(timeout=180)
            for labeller in labellers:
                labeller.join(600)
        finally:
            stop.set()
        check(not any(t.is_alive() for t in labellers), "labellers still running after 10 min")
        refusals = [r for t in labellers for r in t.refusals]
        check(not refusals, f"refused: {refusals[:5]}")
        acknowledged = {k: v for t in labellers for k, v in t.acknowledged.items()}
        labels = sum(n for n, _ in acknowledged.values())
        found = check_ledger(url)
        people = int(scalar(url, "SELECT count(*) FROM labels WHERE person_id IS NOT NULL"))
        check(labels == people == found["labels"], f"acknowledged {labels}, stored {found}")
        check(len(acknowledged) == found["ledger_rows"] == rollouts,
              f"{len(acknowledged)} submissions acknowledged, {found['ledger_rows']} charged, "
              f"{rollouts} roll-outs")  # fmt: skip
        open_tasks = scalar(url, "SELECT count(*) FROM label_tasks WHERE status <> 'done'")
        check(open_tasks == 0, f"{open_tasks} roll-outs never labelled")
        return {
            "server kills": killed,
            "submissions acknowledged": len(acknowledged),
            "labels acknowledged = stored = charged": labels,
            "bodies answered 200 (stored by an earlier try, replayed)": sum(
                t.replayed for t in labellers
            ),
            "requests retried": sum(t.retries for t in labellers),
        }


# ---- drill 2: kill -9 workers at random moments, across every job kind ----------------------

WORKER_RUN = {
    "tiers": [{"tier": "analytical", "demos": 4}],
    "strategy": "transfer_agree",
    "epsilon": 0.0,
    "rollouts_per_round": 2,
    "max_rounds_per_tier": 3,
    **TINY,
}


def _held_jobs(url: str) -> list[tuple[int, str, str, int]]:
    from backend.db.session import Database

    db = Database(url)
    try:
        with db.engine.connect() as conn:
            return [
                tuple(r)
                for r in conn.exec_driver_sql(
                    "SELECT id, kind, lease_owner, attempts FROM jobs WHERE status = 'running'"
                ).all()
            ]
    finally:
        db.dispose()


def drill_worker_kills(
    kills: int, runs: int | None = None, folder: Path | None = None, demos: int = 4
) -> dict:
    """Two workers on `runs` programmatic runs; `kills` times, at a random moment, the worker
    holding a job (of the kind killed least so far, a job on its first or second attempt) is
    killed with SIGKILL and a fresh one started. Then every run must finish, each effect once."""
    # Each run has 1 start_run, 2 plan_round (2 rounds of 2), 4 rollout, 4 label, 2 train,
    # 3 evaluate; enough runs that every kind can be killed kills / 6 times or more.
    runs = runs or max(2, -(-kills // 6) + 1)
    spec = {**WORKER_RUN, "tiers": [{"tier": "analytical", "demos": demos}]}
    with contextlib.ExitStack() as stack:
        folder = folder or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        url = stack.enter_context(shared_postgres())
        system = stack.enter_context(local_system(url, folder, LADDER_WORKER_LEASE_SECONDS="3"))
        system.prepare()
        system.start_server(timeout=300)
        admin = system.admin()
        run_ids = []
        for i in range(runs):
            response = admin.post(f"{API}/runs", json={**spec, "name": f"kill {i}", "seed": i})
            check(response.status_code == 201, response.text)
            run_ids.append(response.json()["id"])
        serial = iter(range(1, 10**6))
        workers = {}
        for _ in range(2):
            name = f"worker-{next(serial)}"
            workers[name] = system.start_worker(name)
        rng = random.Random(kills)
        killed: Counter[str] = Counter()
        deadline = time.monotonic() + 180 + 60 * kills  # workers start slowly on loaded cores
        while sum(killed.values()) < kills:
            if time.monotonic() > deadline:
                raise InvariantBroken(f"only {dict(killed)} kills before the deadline")
            time.sleep(rng.uniform(0.05, 0.6))
            by_pid = {str(p.pid): n for n, p in workers.items() if p.poll() is None}
            candidates = []
            for _job, kind, owner, attempts in _held_jobs(url):
                pid = (owner or "").split(":")[-2] if owner and owner.count(":") >= 2 else ""
                if pid in by_pid and attempts <= 2:
                    candidates.append((killed[kind], rng.random(), kind, by_pid[pid]))
            if not candidates:
                continue
            _, _, kind, name = min(candidates)
            statuses = Counter(s for s in (admin.get(f"{API}/runs/{r}").json()["status"]
                                           for r in run_ids))  # fmt: skip
            if statuses.get("done", 0) == len(run_ids):
                break
            workers[name].send_signal(signal.SIGKILL)
            workers.pop(name).wait()
            killed[kind] += 1
            new = f"worker-{next(serial)}"
            workers[new] = system.start_worker(new)
            say(f"killed {name} in a {kind} job ({sum(killed.values())}/{kills}); started {new}")
        wait_runs_done(admin, run_ids, timeout=600)
        for run_id in run_ids:
            check_run_done(url, admin, run_id, spec["tiers"])
        found = check_ledger(url)
        dead = admin.get(f"{API}/jobs", params={"status": "dead"}).json()
        check(dead == [], f"dead jobs: {dead}")
        retried = scalar(url, "SELECT count(*) FROM jobs WHERE attempts > 1")
        return {
            "worker kills": sum(killed.values()),
            "kills by job kind": dict(killed),
            "runs done": len(run_ids),
            "jobs retried": int(retried),
            "labels stored = charged": found["labels"],
        }


# ---- drill 3: restart PostgreSQL in the middle of a run -------------------------------------

PG_RUN = {
    "name": "postgres restart",
    "tiers": [{"tier": "analytical", "demos": 4}, {"tier": "crowd", "demos": 4}],
    "strategy": "transfer_agree",
    "epsilon": 0.0,
    "rollouts_per_round": 2,
    "max_rounds_per_tier": 3,
    "seed": 5,
    **TINY,
}


def drill_postgres_restarts(restarts: int, folder: Path | None = None) -> dict:
    """An online run (analytical, then crowd labelled by bots) with a server and two workers on a
    cluster of its own, restarted `restarts` times at moments spread over the run."""
    with contextlib.ExitStack() as stack:
        folder = folder or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        # Not under `folder`: the postgres user must reach it (pytest's tmp_path is 0700 root).
        cluster = PostgresCluster(Path(tempfile.mkdtemp(prefix="ladder-pg-")))
        stack.callback(cluster.destroy)
        cluster.create()
        system = stack.enter_context(local_system(cluster.url, folder))
        system.prepare(bots={"crowd": 2})
        system.start_server(timeout=300)
        admin = system.admin()
        response = admin.post(f"{API}/runs", json=PG_RUN)
        check(response.status_code == 201, response.text)
        run_id = response.json()["id"]
        for i in range(2):
            system.start_worker(f"worker-{i + 1}")
        system.start_bots("crowd", 2)
        done_jobs = lambda: int(  # noqa: E731
            scalar(cluster.url, "SELECT count(*) FROM jobs WHERE status = 'done'")
        )
        # Restart after 3, 6, 9, ... jobs are done (the run has ~25): during roll-outs, labels,
        # training and the crowd's rounds alike.
        for n in range(restarts):
            wait_for(lambda n=n: done_jobs() >= 3 * (n + 1), 300, f"{3 * (n + 1)} jobs done")
            say(f"restarting PostgreSQL ({n + 1}/{restarts}) after {done_jobs()} jobs")
            cluster.stop("fast")
            time.sleep(1.0)
            cluster.start()
        wait_runs_done(admin, [run_id], timeout=600)
        check_run_done(cluster.url, admin, run_id, PG_RUN["tiers"])
        found = check_ledger(cluster.url)
        died = {n: p.returncode for n, p in system.processes.items()
                if p.poll() is not None and not n.endswith("bots")}  # fmt: skip
        check(not died, f"processes exited across the restarts: {died}")
        return {
            "PostgreSQL restarts": restarts,
            "run done": 1,
            "labels stored = charged": found["labels"],
            "jobs retried": int(
                scalar(cluster.url, "SELECT count(*) FROM jobs WHERE attempts > 1")
            ),
        }


# ---- drill 4: a full data folder while frames are stored ------------------------------------

FULL_RUN = {
    "name": "full disk",
    "tiers": [{"tier": "analytical", "demos": 2}, {"tier": "crowd", "demos": 2}],
    "strategy": "transfer_agree",
    "epsilon": 0.0,
    "rollouts_per_round": 2,
    "max_rounds_per_tier": 3,
    "seed": 7,
    **TINY,
}


@contextlib.contextmanager
def small_folder(path: Path, megabytes: int) -> Iterator[Path]:
    """A tmpfs of `megabytes` mounted at `path` (Skip when mounting is not allowed)."""
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        raise Skip("a size-limited folder needs root to mount a tmpfs")
    result = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={megabytes}m", "tmpfs", str(path)],
        capture_output=True,
        text=True,
    )
    if result.returncode != 0:
        raise Skip(f"cannot mount a tmpfs here: {result.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def fill(folder: Path, leave_bytes: int) -> Path:
    """Write a filler file until `leave_bytes` are left free in `folder`."""
    filler = folder / "filler"
    free = shutil.disk_usage(folder).free
    with open(filler, "wb") as f:
        chunk = b"\0" * (1 << 20)
        remaining = max(free - leave_bytes, 0)
        while remaining > 0:
            with contextlib.suppress(OSError):
                f.write(chunk[: min(len(chunk), remaining)])
                f.flush()
            remaining -= len(chunk)
    return filler


def drill_full_disk(folder: Path | None = None, full_seconds: float = 20.0) -> dict:
    """SQLite, frames and policies on a 96 MB tmpfs; once the crowd's roll-outs are being stored,
    the folder is filled to the last 64 KB for `full_seconds`, while a labeller submits."""
    with contextlib.ExitStack() as stack:
        folder = folder or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        data = stack.enter_context(small_folder(folder / "data", 96))
        url = f"sqlite:///{data / 'ladder.db'}"
        (folder / "logs").mkdir()
        (data / "logs").symlink_to(folder / "logs")  # the processes' logs outside the full folder
        system = LocalSystem(data, url)
        stack.callback(close, system)
        system.prepare(bots={"crowd": 1})
        system.start_server(timeout=300)
        admin = system.admin()
        response = admin.post(f"{API}/runs", json=FULL_RUN)
        check(response.status_code == 201, response.text)
        run_id = response.json()["id"]
        system.start_worker("worker-1")
        stop = threading.Event()
        stack.callback(stop.set)
        labeller = Labeller(system.url, "crowd-bot-1", stop, wait=True)
        # The crowd tier's first roll-out jobs are running: fill the folder.
        wait_for(lambda: _rollouts_of_tier(url, run_id, "crowd") >= 1, 300, "a crowd roll-out")
        filler = fill(data, 64 * 1024)
        say(f"data folder full ({shutil.disk_usage(data).free} bytes free)")
        labeller.start()
        t_full = time.monotonic()
        health = []
        while time.monotonic() - t_full < full_seconds:
            with contextlib.suppress(httpx.HTTPError):
                health.append(httpx.get(f"{system.url}{API}/health", timeout=10).json()["status"])
            time.sleep(1.0)
        # The worker queues such a job again without spending an attempt (worker/loop.py).
        failed_jobs = system.log_tail("worker-1").count(": storage full (")
        filler.unlink()
        say("space freed")
        wait_runs_done(admin, [run_id], timeout=600)
        stop.set()
        labeller.join(120)
        check(not labeller.is_alive(), "the labeller did not finish")
        check(not labeller.refusals, f"refused: {labeller.refusals}")
        check("storage full" in health, f"/health while full: {Counter(health)}")
        check_run_done(url, admin, run_id, FULL_RUN["tiers"])
        found = check_ledger(url)
        acknowledged = sum(n for n, _ in labeller.acknowledged.values())
        people = int(scalar(url, "SELECT count(*) FROM labels WHERE person_id IS NOT NULL"))
        check(acknowledged == people, f"acknowledged {acknowledged}, stored {people}")
        missing = _missing_frame_files(url, data)
        check(missing == 0, f"{missing} stored frames have no file")
        return {
            "seconds full": full_seconds,
            "/health answers while full": dict(Counter(health)),
            "507 storage full answers to the labeller": labeller.storage_full,
            "job attempts put back for want of space": failed_jobs,
            "labels acknowledged = stored": acknowledged,
            "labels stored = charged": found["labels"],
            "run done": 1,
        }


def _rollouts_of_tier(url: str, run_id: int, tier: str) -> int:
    return int(
        scalar(
            url,
            "SELECT count(*) FROM rollouts WHERE run_id = :run AND tier = :tier",
            run=run_id,
            tier=tier,
        )
    )


def _missing_frame_files(url: str, data: Path) -> int:
    from backend.db.frames import FrameStore
    from backend.db.session import Database

    db = Database(url)
    store = FrameStore(data / "frames")
    try:
        with db.engine.connect() as conn:
            keys = [r[0] for r in conn.exec_driver_sql("SELECT DISTINCT image_key FROM frames")]
    finally:
        db.dispose()
    return sum(not store.exists(k) for k in keys)


# ---- the script -------------------------------------------------------------------------------

DRILLS = ("server", "worker", "postgres", "full")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drills", default=",".join(DRILLS), help="comma-separated")
    parser.add_argument("--server-kills", type=int, default=10)
    parser.add_argument("--worker-kills", type=int, default=20)
    parser.add_argument("--pg-restarts", type=int, default=3)
    parser.add_argument("--full-seconds", type=float, default=30.0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    results: dict[str, Any] = {}
    failed = False
    for drill in args.drills.split(","):
        started = time.monotonic()
        say(f"drill {drill} ...")
        try:
            if drill == "server":
                out = drill_server_kills(args.server_kills)
            elif drill == "worker":
                out = drill_worker_kills(args.worker_kills)
            elif drill == "postgres":
                out = drill_postgres_restarts(args.pg_restarts)
            elif drill == "full":
                out = drill_full_disk(full_seconds=args.full_seconds)
            else:
                parser.error(f"unknown drill {drill!r} (one of {', '.join(DRILLS)})")
            out["invariants"] = "held"
        except Skip as exc:
            out = {"skipped": str(exc)}
        except InvariantBroken as exc:
            out = {"invariants": f"BROKEN: {exc}"}
            failed = True
        out["seconds"] = round(time.monotonic() - started, 1)
        results[drill] = out
        print(f"{drill}: " + "; ".join(f"{k}: {v}" for k, v in out.items()), flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
