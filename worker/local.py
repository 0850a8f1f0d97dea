"""The deployed topology on one machine, as real processes: a server, N workers, bots.

What docker-compose.yml runs in containers, run here as subprocesses of the current Python
(`python -m backend serve|worker|bots`), each with its own log file. The end-to-end tests and
benchmarks/worker.py use it; every process is started in its own session, so signals go only where
they are sent, and `close()` stops whatever is still running.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from backend import health
from backend.health import free_port

ADMIN = ("admin", "admin-password-1")
BOT_PASSWORD = "bot-password-1"


def system_env(data_dir: Path, database_url: str, **extra: str) -> dict[str, str]:
    """Environment for every process: the database, the data folder, cheap password hashes,
    short leases and quick polling (tests and benchmarks), one torch thread per process."""
    env = dict(os.environ)
    for key in list(env):
        if key.startswith("LADDER_") or key == "DATABASE_URL":
            del env[key]
    env.update(
        {
            "LADDER_DATA_DIR": str(data_dir),
            "DATABASE_URL": database_url,
            "LADDER_SECRET_KEY": "local-system-secret-" + "x" * 32,
            "LADDER_ARGON2_TIME_COST": "1",
            "LADDER_ARGON2_MEMORY_KIB": "64",
            "LADDER_ARGON2_PARALLELISM": "1",
            "LADDER_WORKER_LEASE_SECONDS": "4",
            "LADDER_WORKER_HEARTBEAT_SECONDS": "1",
            "LADDER_WORKER_POLL_SECONDS": "0.2",
            "LADDER_WORKER_SWEEP_SECONDS": "0.5",
            "LADDER_WORKER_RETRY_BASE_SECONDS": "0.5",
            "LADDER_WORKER_TORCH_THREADS": "1",
            "PYTHONUNBUFFERED": "1",
        }
    )
    env.update(extra)
    return env


@dataclass
class LocalSystem:
    data_dir: Path
    database_url: str
    env: dict[str, str] = field(default_factory=dict)
    port: int = 0
    processes: dict[str, subprocess.Popen] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.env = {**system_env(self.data_dir, self.database_url), **self.env}
        self.port = self.port or free_port()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def logs(self) -> Path:
        path = self.data_dir / "logs"
        path.mkdir(exist_ok=True)
        return path

    # -- processes -------------------------------------------------------------------------------

    def spawn(self, name: str, args: list[str], **env: str) -> subprocess.Popen:
        """`python -m backend <args>` as process `name`, logging to logs/<name>.log."""
        log = open(self.logs / f"{name}.log", "ab")  # noqa: SIM115 - closed with the process
        process = subprocess.Popen(
            [sys.executable, "-m", "backend", *args],
            env={**self.env, **env},
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        log.close()
        self.processes[name] = process
        return process

    def ladder(self, *args: str) -> subprocess.CompletedProcess:
        """Run a `ladder` command to completion (migrate, users create)."""
        result = subprocess.run(
            [sys.executable, "-m", "backend", *args],
            env=self.env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        if result.returncode != 0:
            raise RuntimeError(f"ladder {' '.join(args)} failed: {result.stderr[-2000:]}")
        return result

    def prepare(self, bots: dict[str, int] | None = None) -> None:
        """Migrate, create the admin and the bots' accounts (in this process: faster than
        `ladder migrate` and `ladder users create` subprocesses, and the same code)."""
        from backend.db.migrate import upgrade
        from backend.db.people import create_person
        from backend.db.session import Database
        from backend.settings import Settings

        settings = Settings(
            data_dir=self.data_dir,
            database_url=self.database_url,
            argon2_time_cost=1,
            argon2_memory_kib=64,
            argon2_parallelism=1,
        )
        upgrade(self.database_url)
        db = Database(self.database_url)
        try:
            with db.session() as session:
                create_person(session, ADMIN[0], ADMIN[1], "admin", settings)
                for tier, count in (bots or {}).items():
                    for i in range(count):
                        create_person(session, f"{tier}-bot-{i + 1}", BOT_PASSWORD, tier, settings)
        finally:
            db.dispose()

    def start_server(self, timeout: float = 120.0) -> None:
        with open(self.logs / "server.log", "ab") as log:
            try:
                self.processes["server"] = health.start_server(
                    self.env, self.port, stdout=log, timeout=timeout, start_new_session=True
                )
            except RuntimeError as exc:
                raise RuntimeError(f"{exc}: {self.log_tail('server')}") from None

    def start_worker(self, name: str, **env: str) -> subprocess.Popen:
        return self.spawn(name, ["worker", "--log-level", "info"], **env)

    def start_bots(
        self, tier: str, count: int = 1, *, pace: str = "fast", expert_effort: str | None = "quick"
    ) -> subprocess.Popen:
        """`count` bots of `tier` until the runs are done; the simulated expert's planning at
        `expert_effort` (None: the bots' default)."""
        effort = ["--expert-effort", expert_effort] if expert_effort else []
        return self.spawn(
            f"{tier}-bots",
            ["bots", "--tier", tier, "--count", str(count), "--url", self.url, "--pace", pace]
            + ["--until-done", *effort, "--poll-seconds", "0.3"],
            LADDER_BOT_PASSWORD=BOT_PASSWORD,
        )

    def log_tail(self, name: str, chars: int = 100_000) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text(errors="replace")[-chars:] if path.exists() else ""

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout: float = 40.0) -> int | None:
        process = self.processes.get(name)
        if process is None:
            return None
        if process.poll() is None:
            process.send_signal(sig)
            try:
                process.wait(timeout)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        return process.returncode

    def close(self) -> None:
        for name in list(self.processes)[::-1]:
            self.stop(name, timeout=15.0)

    # -- the API ------------------------------------------------------------------------------

    def admin(self) -> httpx.Client:
        client = httpx.Client(base_url=self.url, timeout=30)
        token = client.post(
            "/api/v1/auth/token", data={"username": ADMIN[0], "password": ADMIN[1]}
        ).json()["access_token"]
        client.headers["Authorization"] = f"Bearer {token}"
        return client

    def wait_for(
        self,
        condition: Callable[[], Any],
        timeout: float,
        what: str,
        every: float = 0.25,
    ) -> Any:
        """Poll `condition` until it returns something truthy; RuntimeError with logs if not."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = condition()
            if value:
                return value
            dead = [
                n
                for n, p in self.processes.items()
                if p.poll() not in (None, 0) and p.returncode not in (-9, -15)
            ]
            if dead and "server" in dead:
                break
            time.sleep(every)
        tails = "\n".join(f"--- {n}\n{self.log_tail(n, 1500)}" for n in self.processes)
        raise RuntimeError(f"timed out after {timeout}s waiting for {what}\n{tails}")
