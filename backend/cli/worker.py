"""`ladder worker [--concurrency N]`: run the job loop that drives online runs.

Settings come from the environment (DATABASE_URL, LADDER_DATA_DIR, LADDER_WORKER_LEASE_SECONDS, ...;
see worker/settings.py). With --concurrency N > 1 the command supervises N worker processes (a
crashed one is restarted) and passes SIGTERM/SIGINT on to them; each finishes or releases the job
in hand before it exits.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import time


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "worker", help="run the job loop: roll-outs, labels, training, evaluation of online runs"
    )
    parser.add_argument(
        "--concurrency", type=int, default=1, metavar="N", help="worker processes (default 1)"
    )
    parser.add_argument(
        "--idle-exit",
        type=float,
        default=None,
        metavar="SECONDS",
        help="exit after this long without work (default: run until stopped)",
    )
    parser.add_argument(
        "--log-level", default="info", choices=("debug", "info", "warning", "error")
    )
    parser.set_defaults(func=cmd_worker)


def _configure_logging(level: str) -> None:
    from backend.logs import configure_logging
    from backend.settings import get_settings

    configure_logging(level, get_settings().log_format, "worker")


def cmd_worker(args: argparse.Namespace) -> int:
    if args.concurrency < 1:
        raise ValueError(f"--concurrency must be >= 1, got {args.concurrency}")
    if args.idle_exit is not None and args.idle_exit < 0:
        raise ValueError(f"--idle-exit must be >= 0, got {args.idle_exit}")
    _configure_logging(args.log_level)
    if args.concurrency > 1:
        return _supervise(args)
    return _run_one(args)


def _run_one(args: argparse.Namespace) -> int:
    import torch

    from backend import metrics
    from backend.cli._database import open_database
    from backend.db.session import shown_url
    from worker.handlers import HANDLERS, Sweep
    from worker.loop import Worker
    from worker.settings import WorkerSettings

    worker_settings = WorkerSettings()
    torch.set_num_threads(worker_settings.torch_threads)
    settings, db = open_database(wait_seconds=worker_settings.database_wait_seconds)
    # The server's /metrics reads this folder: jobs, durations, programmatic labels.
    metrics.enable(settings.metrics_folder)
    worker = Worker(db, settings, worker_settings, handlers=HANDLERS, sweep=Sweep())
    worker.install_signal_handlers()
    log = logging.getLogger("ladder.worker")
    log.info(
        "worker %s on %s, lease %.0fs",
        worker.name,
        shown_url(db.url),
        worker_settings.lease_seconds,
    )
    try:
        processed = worker.run(idle_exit_seconds=args.idle_exit)
    finally:
        db.dispose()
    log.info("worker %s stopped after %d jobs", worker.name, processed)
    return 0


def _supervise(args: argparse.Namespace) -> int:
    log = logging.getLogger("ladder.worker")
    env = dict(os.environ)
    command = [sys.executable, "-m", "backend", "worker", "--log-level", args.log_level]
    if args.idle_exit is not None:
        command += ["--idle-exit", str(args.idle_exit)]
    stopping = False

    def on_signal(signum: int, _frame: object) -> None:
        nonlocal stopping
        stopping = True
        for child in children:
            if child.poll() is None:
                child.send_signal(signum)

    children = [subprocess.Popen(command, env=env) for _ in range(args.concurrency)]
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    log.info("supervising %d worker processes: %s", len(children), [c.pid for c in children])
    while True:
        alive = [c for c in children if c.poll() is None]
        if not alive and (stopping or args.idle_exit is not None):
            break
        if not stopping and args.idle_exit is None:
            for i, child in enumerate(children):
                if child.poll() is not None:
                    log.warning("worker %s exited with %s; restarting", child.pid, child.returncode)
                    children[i] = subprocess.Popen(command, env=env)
        time.sleep(0.5)
    return max((c.returncode or 0) for c in children)
