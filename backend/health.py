"""Starting a Ladder server in its own process and waiting for it to answer (`ladder up`, the local
system, tests, benchmarks)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from typing import IO, TYPE_CHECKING

import httpx

if TYPE_CHECKING:
    from backend.settings import Settings


def wait_until_healthy(
    url: str,
    *,
    timeout: float,
    process: subprocess.Popen | None = None,
    interval: float = 0.2,
) -> bool:
    """Poll `url`/api/v1/health until it answers 200: True then; False when `timeout` seconds
    pass or `process` (the server) exits first. Callers word their own error."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            return False
        try:
            if httpx.get(f"{url}/api/v1/health", timeout=2.0).status_code == 200:
                return True
        except httpx.HTTPError:
            pass  # not listening yet
        time.sleep(interval)
    return False


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def server_env(settings: Settings, **extra: str) -> dict[str, str]:
    """This process's environment with `settings`' data folder, database, secret, password
    hashing and assignment lease, and `extra`: what makes `ladder serve` run on those settings."""
    return {
        **os.environ,
        "LADDER_DATA_DIR": str(settings.data_dir),
        "DATABASE_URL": settings.sqlalchemy_url,
        "LADDER_SECRET_KEY": settings.secret,
        "LADDER_ARGON2_TIME_COST": str(settings.argon2_time_cost),
        "LADDER_ARGON2_MEMORY_KIB": str(settings.argon2_memory_kib),
        "LADDER_ARGON2_PARALLELISM": str(settings.argon2_parallelism),
        "LADDER_ASSIGNMENT_LEASE_SECONDS": str(settings.assignment_lease_seconds),
        **extra,
    }


def start_server(
    env: Mapping[str, str],
    port: int,
    *,
    host: str = "127.0.0.1",
    log_level: str = "warning",
    stdout: int | IO[bytes] | None = subprocess.DEVNULL,
    timeout: float = 120.0,
    start_new_session: bool = False,
) -> subprocess.Popen:
    """`ladder serve` on `host`:`port` with `env`, its output (and errors) to `stdout` (None:
    this process's); the process, once it answers. RuntimeError, the process stopped, if it
    does not in `timeout` seconds (with its output, where `stdout` is subprocess.PIPE).
    start_new_session: its own session, so a Ctrl-C in this terminal reaches only this process."""
    command = [sys.executable, "-m", "backend", "serve", "--host", host, "--port", str(port)]
    process = subprocess.Popen(
        [*command, "--log-level", log_level],
        env=dict(env),
        stdout=stdout,
        stderr=subprocess.STDOUT if stdout is not None else None,
        start_new_session=start_new_session,
    )
    up = False
    try:
        up = wait_until_healthy(f"http://{host}:{port}", timeout=timeout, process=process)
    finally:
        exited = process.poll()
        if not up and exited is None:  # too slow, or interrupted: leave no server behind
            process.kill()
            process.wait()
    if up:
        return process
    output = process.stdout.read().decode(errors="replace") if process.stdout else ""
    if process.stdout:
        process.stdout.close()
    why = f"exited with {exited}" if exited is not None else f"did not answer in {timeout:.0f} s"
    raise RuntimeError(f"the server on port {port} {why}" + (f":\n{output}" if output else ""))
