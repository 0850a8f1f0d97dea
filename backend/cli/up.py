"""`ladder up`: the whole system on this machine, in one command.

Migrates the database (SQLite in LADDER_DATA_DIR unless DATABASE_URL says otherwise), creates the
admin account (password from LADDER_ADMIN_PASSWORD, else generated and printed once), seeds a demo
run (analytical -> crowd -> expert, small demo counts), starts the web server and a worker as
subprocesses, and prints the URL. With --bots, simulated crowd workers and an expert label the
demo run's human tiers too, so it runs to the end by itself. Ctrl-C stops everything cleanly.
"""

from __future__ import annotations

import argparse
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from backend.supervisors.tiers import Tier

ADMIN_USERNAME = "admin"
DEMO_RUN_NAME = "demo"
# Small enough that 2 cores finish it within 10 minutes with the simulated labellers (8.4 min,
# 18 Dec), and big enough to show learning on the score-against-cost plot: the run's own network
# and training settings (RunSpec's defaults), a few demonstrations per tier, tiers and costs the
# paper's. The analytical tier gives most of the data, `aggregate` keeps it when the people's few
# on-policy roll-outs arrive, their frames count only until the policy has gone wrong
# (label_until_diverged: the rest repeat "pull back" from states its mistake led to), and half
# the test set scores each policy version. Two expert bots label the expert's two roll-outs side
# by side.
DEMO_RUN: dict[str, Any] = {
    "name": DEMO_RUN_NAME,
    "tiers": [
        {"tier": "analytical", "demos": 10},
        {"tier": "crowd", "demos": 2},
        {"tier": "expert", "demos": 2},
    ],
    "strategy": "aggregate",
    "epsilon": 0.05,
    "rollouts_per_round": 10,
    "max_rounds_per_tier": 3,
    "label_until_diverged": 5,
    "seed": 0,
    "eval_configs": 10,
}
BOTS: tuple[tuple[Tier, int], ...] = ((Tier.crowd, 2), (Tier.expert, 2))


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "up", help="migrate, seed a demo run, start the server and a worker (Ctrl-C stops)"
    )
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="address the server listens on (default 127.0.0.1: this machine only; "
        "0.0.0.0 for every network interface)",
    )
    parser.add_argument(
        "--port", type=int, default=8000, help="port the server listens on (default 8000)"
    )
    parser.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        metavar="PATH",
        help="the data folder: the SQLite database, frames, policies, the secret key (default "
        "LADDER_DATA_DIR, else ./data); the server, worker and bots all use it",
    )
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument(
        "--bots", action="store_true", help="also start simulated crowd and expert labellers"
    )
    parser.add_argument(
        "--bot-pace",
        default="human",
        choices=("human", "fast"),
        help="with --bots: human (they pause to look and decide, as a person would) or fast "
        "(no pauses) (default human)",
    )
    parser.add_argument("--no-demo", action="store_true", help="do not seed the demo run")
    parser.set_defaults(func=cmd_up)


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def prepare(*, seed_demo: bool = True, bots: bool = False) -> dict[str, Any]:
    """Migrate, create the admin (and bot accounts), seed the demo run. Idempotent.

    Returns {"url": database URL, "admin_password": str | None (only when just generated),
    "admin_created": bool, "bot_password": str | None, "demo_run_id": int | None}.
    """
    from sqlalchemy import select

    from backend.db.migrate import upgrade
    from backend.db.models import Role, Run
    from backend.db.people import create_person, get_person_by_username
    from backend.db.runs import create_run
    from backend.db.schemas import RunCreate
    from backend.db.session import Database
    from backend.settings import get_settings

    settings = get_settings()
    settings.ensure_data_dir()
    url = settings.sqlalchemy_url
    upgrade(url)
    out: dict[str, Any] = {
        "url": url,
        "admin_password": None,
        "admin_created": False,
        "bot_password": None,
    }
    db = Database(url, sqlite_busy_timeout_ms=settings.sqlite_busy_timeout_ms)
    try:
        with db.session() as session:
            if get_person_by_username(session, ADMIN_USERNAME) is None:
                password = os.environ.get("LADDER_ADMIN_PASSWORD")
                if not password:
                    password = secrets.token_urlsafe(12)
                    out["admin_password"] = password
                create_person(session, ADMIN_USERNAME, password, Role.admin, settings)
                out["admin_created"] = True
            if bots:
                out["bot_password"] = os.environ.get("LADDER_BOT_PASSWORD") or (
                    secrets.token_urlsafe(16)
                )
                from backend.bots import bot_username
                from backend.db.people import hash_password

                for tier, count in BOTS:
                    for i in range(count):
                        name = bot_username(tier, i + 1)
                        person = get_person_by_username(session, name)
                        if person is None:
                            create_person(session, name, out["bot_password"], tier, settings)
                        else:  # bots' password is per start: set it again
                            person.password_hash = hash_password(out["bot_password"], settings)
            demo = session.scalars(select(Run).where(Run.name == DEMO_RUN_NAME)).first()
            if demo is None and seed_demo:
                demo = create_run(session, RunCreate(**DEMO_RUN))
            out["demo_run_id"] = demo.id if demo is not None else None
    finally:
        db.dispose()
    return out


def _stop(processes: list[tuple[str, subprocess.Popen]], timeout: float = 40.0) -> None:
    """SIGTERM each (bots first, then the worker, then the server), then wait; kill stragglers."""
    for _name, process in processes:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for _name, process in processes:
        try:
            process.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def cmd_up(args: argparse.Namespace) -> int:
    if args.data_dir is not None:
        # Through the environment, so the server, worker and bots started below use it too.
        os.environ["LADDER_DATA_DIR"] = str(args.data_dir.expanduser().resolve())
        from backend.settings import get_settings

        get_settings.cache_clear()
    if not 0 < args.port < 65536:
        raise ValueError(f"--port must be 1-65535, got {args.port}")
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if not _port_free(args.host, args.port):
        raise ValueError(f"port {args.port} on {args.host} is in use; choose another with --port")
    state = prepare(seed_demo=not args.no_demo, bots=args.bots)
    url = f"http://{args.host}:{args.port}"
    python = [sys.executable, "-m", "backend"]
    # Own sessions: Ctrl-C reaches only this process, which stops the children in order.
    spawn: dict[str, Any] = {"start_new_session": True}
    stopping = False

    def on_signal(_signum: int, _frame: object) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    from backend.health import start_server

    try:  # its output to this terminal, as the worker's and the bots'
        server = start_server(os.environ, args.port, host=args.host, stdout=None, **spawn)
    except RuntimeError as exc:
        raise ValueError(str(exc)) from None
    processes: list[tuple[str, subprocess.Popen]] = []
    try:
        worker = subprocess.Popen(
            [*python, "worker", "--concurrency", str(args.workers), "--log-level", "warning"],
            **spawn,
        )
        processes.append(("worker", worker))
        if args.bots:
            env = dict(os.environ, LADDER_BOT_PASSWORD=state["bot_password"])
            for tier, count in BOTS:
                bots = subprocess.Popen(
                    [
                        *python,
                        "bots",
                        "--tier",
                        tier,
                        "--count",
                        str(count),
                        "--url",
                        url,
                        "--pace",
                        args.bot_pace,
                        "--quiet",
                    ],
                    env=env,
                    **spawn,
                )
                processes.insert(0, (f"{tier} bots", bots))
        processes.append(("server", server))
        print(f"\nLadder is running at {url}/", flush=True)
        if state["admin_password"]:
            print(
                f"  admin account: {ADMIN_USERNAME} / {state['admin_password']}  "
                "(shown once; set LADDER_ADMIN_PASSWORD to choose it)",
                flush=True,
            )
        elif state["admin_created"]:
            print(
                f"  admin account: {ADMIN_USERNAME} (password from LADDER_ADMIN_PASSWORD)",
                flush=True,
            )
        else:
            print(f"  admin account: {ADMIN_USERNAME} (exists; password unchanged)", flush=True)
        if state["demo_run_id"] is not None:
            print(f"  demo run {state['demo_run_id']}: analytical -> crowd -> expert", flush=True)
        if args.bots:
            from backend.bots import bot_username

            names = [bot_username(t.value, i + 1) for t, n in BOTS for i in range(n)]
            print(f"  simulated labellers: {', '.join(names)}", flush=True)
        print(f"  database: {state['url'].split('@')[-1]}", flush=True)
        print("  Ctrl-C stops the server and the worker.\n", flush=True)
        while not stopping:
            for name, process in processes:
                if process.poll() is not None and not stopping:
                    if name.endswith("bots") and process.returncode == 0:
                        continue
                    print(
                        f"ladder up: the {name} exited with status {process.returncode}",
                        file=sys.stderr,
                    )
                    stopping = True
            time.sleep(0.3)
    finally:
        print("stopping ...", file=sys.stderr, flush=True)
        _stop(processes or [("server", server)])
    return 0
