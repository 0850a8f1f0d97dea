"""Benchmark of the labelling write path below HTTP: one take + submit cycle's database work.

What `POST /assignments` and `POST /assignments/{id}/labels` run in their write transactions
(api.routers.labelling.lease_work and the submission: known answers taken out, submit_labels),
the assignment's JSON built as the POST answers it, on a fresh database of crowd roll-outs of
100 frames, one thread (no HTTP, no contention): the server's own cost of labelling, the part
that SQL and serialisation choices change. Medians of `--repeats` batches of `--cycles` cycles.
Beside it, the token check every authenticated request makes (api.deps.token_principal, in
its read transaction).

    .venv/bin/python benchmarks/labelling_db.py                 # SQLite and PostgreSQL
    .venv/bin/python benchmarks/labelling_db.py --backends sqlite

Compare rows of one machine (run it before and after a change, on the same machine).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import psycopg

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from api import PG_ADMIN, prepare  # noqa: E402

from backend.api.deps import token_principal  # noqa: E402
from backend.api.routers.labelling import assignment_json, lease_work  # noqa: E402
from backend.api.security import TokenSubject  # noqa: E402
from backend.db import known_answers  # noqa: E402
from backend.db.labelling import submit_labels  # noqa: E402
from backend.db.migrate import upgrade  # noqa: E402
from backend.db.models import Person  # noqa: E402
from backend.db.session import Database  # noqa: E402
from backend.settings import Settings  # noqa: E402

CONTROL = [0.05, 0.005, 0.0, 0.0]


def database_url(backend: str, work: Path) -> str:
    if backend == "sqlite":
        return f"sqlite:///{work / 'ladder.db'}"
    name = f"ladder_bench_db_{os.getpid()}"
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        conn.execute(f'CREATE DATABASE "{name}"')
    return f"postgresql+psycopg://{PG_ADMIN.split('://', 1)[1].rsplit('/', 1)[0]}/{name}"


def bench(backend: str, cycles: int, repeats: int) -> dict[str, float]:
    work = Path(tempfile.mkdtemp(prefix=f"ladder-bench-db-{backend}-"))
    url = database_url(backend, work)
    settings = Settings(data_dir=work / "data", database_url=url, secret_key="b" * 48)
    upgrade(url)
    db = Database(url)
    prepare(db, settings, cycles * repeats + 1, 1)
    with db.session(write=False) as session:
        person = session.query(Person).filter_by(username="bench0").one().id
    take_ms, submit_ms = [], []
    for _ in range(repeats):
        take = submit = 0.0
        for _ in range(cycles):
            t0 = time.perf_counter()
            with db.connection() as connection:
                leased = lease_work(connection, person, "crowd", 600.0)
                body = assignment_json(*leased)
            t1 = time.perf_counter()
            assignment, frames = leased[0], leased[1]
            labels = [(row[0], list(CONTROL)) for row in frames]
            with db.connection() as connection:
                real = known_answers.take_known_answer_labels(
                    connection, assignment.id, person, labels, set()
                )
                submission = submit_labels(connection, assignment.id, person, real)
            t2 = time.perf_counter()
            assert body and submission.created and submission.labels == len(frames)
            take += t1 - t0
            submit += t2 - t1
        take_ms.append(take / cycles * 1e3)
        submit_ms.append(submit / cycles * 1e3)
    subject = TokenSubject(person, time.time(), time.time() + 3600, "0" * 64)
    token_us = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(cycles * 10):
            with db.connection(write=False) as connection:
                token_principal(connection, subject)
        token_us.append((time.perf_counter() - t0) / (cycles * 10) * 1e6)
    db.dispose()
    return {
        "take": statistics.median(take_ms),
        "submit": statistics.median(submit_ms),
        "token": statistics.median(token_us),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backends", default="sqlite,postgres")
    parser.add_argument("--cycles", type=int, default=100, help="cycles per batch")
    parser.add_argument("--repeats", type=int, default=5, help="batches (medians over them)")
    args = parser.parse_args()
    print(
        f"{'backend':<10}{'take ms':>10}{'submit ms':>11}{'cycle ms':>10}"
        f"{'token check us':>16}  (medians of batches)"
    )
    for backend in args.backends.split(","):
        result = bench(backend, args.cycles, args.repeats)
        cycle = result["take"] + result["submit"]
        print(
            f"{backend:<10}{result['take']:>10.2f}{result['submit']:>11.2f}{cycle:>10.2f}"
            f"{result['token']:>16.0f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
