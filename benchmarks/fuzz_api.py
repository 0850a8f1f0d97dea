"""Fuzzing the whole API (issue 12, build 1): schemathesis over the app's OpenAPI document, as
each role and as nobody, against a real server process (`ladder serve`).

For every operation of /openapi.json and every caller (crowd, expert, admin: a fresh token for
every request, so a generated sign-out ends only its own; nobody: no token), hypothesis generates
--examples requests that fit the schema (positive) and --examples that do not (negative: wrong
types, missing fields, out-of-range values). Each response is checked:

- no server error (no 5xx, except 503/507 where the operation documents them);
- its status code is one the operation documents;
- its Content-Type and body match what the document says for that status;
- every error is JSON {"detail": ...} (API.md, "Errors").

The database is seeded first (runs, crowd and expert roll-outs queued, labels, a policy version,
an evaluation), so generated small ids name real objects. Prints the requests and failures per
caller and the statuses seen; exit status 1 on any failure, or if the server logged a traceback.

    .venv/bin/python benchmarks/fuzz_api.py                                # SQLite
    .venv/bin/python benchmarks/fuzz_api.py --backend postgres            # PostgreSQL
    .venv/bin/python benchmarks/fuzz_api.py --examples 5 --roles nobody   # quicker
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import hypothesis
import psycopg
import requests
import schemathesis
from hypothesis import HealthCheck, Phase, given
from schemathesis import DataGenerationMethod
from schemathesis.checks import not_a_server_error
from schemathesis.exceptions import SkipTest
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from backend import health  # noqa: E402
from backend.api.security import create_access_token  # noqa: E402
from backend.db.frames import FrameStore  # noqa: E402
from backend.db.labelling import record_programmatic_labels  # noqa: E402
from backend.db.migrate import upgrade  # noqa: E402
from backend.db.people import create_person  # noqa: E402
from backend.db.policies import add_evaluation, add_policy_version, policy_store  # noqa: E402
from backend.db.rollouts import create_rollout, queue_for_labelling, random_frames  # noqa: E402
from backend.db.runs import create_run  # noqa: E402
from backend.db.schemas import RunCreate  # noqa: E402
from backend.db.session import Database  # noqa: E402
from backend.settings import Settings  # noqa: E402

CALLERS = ("nobody", "crowd", "expert", "admin")
PG_ADMIN = os.environ.get("LADDER_BENCH_PG_ADMIN", "postgresql://postgres@127.0.0.1:5432/test")
SECRET = "fuzz-secret-key-" + "x" * 32
PASSWORD = "fuzzing password"
TIMEOUT_S = 120  # a shared, loaded machine: slow is not what this measures
CHECKS = (
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
)
# FastAPI writes OpenAPI 3.1, which schemathesis 3 supports behind this switch.
schemathesis.experimental.OPEN_API_3_1.enable()


@dataclass
class Tally:
    """What one caller's requests got."""

    requests: int = 0
    statuses: collections.Counter = field(default_factory=collections.Counter)
    failures: dict[tuple[str, str], str] = field(default_factory=dict)  # (operation, check): one


def seed_world(settings: Settings) -> dict[str, tuple[int, str, str]]:
    """Runs 1-3 with crowd and expert roll-outs queued, labels, a policy and an evaluation; an
    account per role. Returns role -> (person id, username, role)."""
    db = Database(settings.sqlalchemy_url)
    store = FrameStore(settings.frames_dir)
    people = {}
    try:
        with db.session() as session:
            for name in ("fuzz-a", "fuzz-b", "fuzz-c"):
                run_id = create_run(
                    session,
                    RunCreate(
                        name=name,
                        tiers=[
                            {"tier": "analytical", "demos": 100},
                            {"tier": "crowd", "demos": 60},
                            {"tier": "expert", "demos": 60},
                        ],
                    ),
                ).id
                for seed, tier in enumerate(("crowd", "crowd", "expert", "expert", None)):
                    rollout = create_rollout(
                        session, run_id, 0, None, random_frames(5, seed), store, seed=seed
                    )
                    if tier:
                        queue_for_labelling(session, rollout.id, tier)
                record_programmatic_labels(
                    session, run_id, rollout.id, "analytical", [[0.0] * 4] * 5, f"fuzz{run_id}"
                )
                add_policy_version(
                    session, run_id, "analytical", 0, b"w", policy_store(settings.policies_dir)
                )
                add_evaluation(session, run_id, 1, [0, 1, 2])
            for role in ("crowd", "expert", "admin"):
                # Names the generator would not hit: a generated PATCH /users/{username} does not
                # disable the fuzzing accounts themselves.
                person = create_person(session, f"fuzzer-{role}-7f3a", PASSWORD, role, settings)
                people[role] = (person.id, person.username, person.role)
    finally:
        db.dispose()
    return people


def _database(backend: str) -> tuple[str, str | None]:
    """(SQLAlchemy URL, PostgreSQL database to drop afterwards) for a fresh database."""
    if backend == "sqlite":
        return "", None
    name = f"ladder_fuzz_{os.getpid()}"
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        conn.execute(f'CREATE DATABASE "{name}"')
    host = PG_ADMIN.split("://", 1)[1].rsplit("/", 1)[0]
    return f"postgresql+psycopg://{host}/{name}", name


def start_server(data_dir: Path, url: str, port: int, log: Path) -> subprocess.Popen:
    with socket.socket() as probe:  # another server on the port would answer in its place
        if probe.connect_ex(("127.0.0.1", port)) == 0:
            raise SystemExit(f"port {port} is already in use: pass another --port")
    env = dict(os.environ, LADDER_DATA_DIR=str(data_dir), LADDER_SECRET_KEY=SECRET)
    if url:
        env["DATABASE_URL"] = url
    with log.open("wb") as out:
        try:
            return health.start_server(env, port, log_level="info", stdout=out, timeout=300)
        except RuntimeError:
            raise SystemExit(f"the server did not start: {log.read_text()[-2000:]}") from None


def with_inclusive_bounds(node):
    """The document with `minimum` beside every numeric `exclusiveMinimum` (and `maximum` beside
    `exclusiveMaximum`), the same set of values: schemathesis 3 builds its negative examples
    assuming OpenAPI 3.0's boolean exclusiveMinimum, which needs a minimum (KeyError otherwise)."""
    if isinstance(node, list):
        return [with_inclusive_bounds(value) for value in node]
    if not isinstance(node, dict):
        return node
    out = {key: with_inclusive_bounds(value) for key, value in node.items()}
    for exclusive, inclusive in (("exclusiveMinimum", "minimum"), ("exclusiveMaximum", "maximum")):
        bound = out.get(exclusive)
        if isinstance(bound, int | float) and not isinstance(bound, bool):
            out.setdefault(inclusive, bound)
    return out


def _text(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:300]


def _fuzz_test(operation, method, base_url, session, callers, tallies, examples: int):
    """A hypothesis test sending each request it generates for `operation` as every caller
    (callers: name -> fresh headers), recording each answer in tallies[name]."""

    @hypothesis.settings(
        max_examples=examples,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        phases=[Phase.explicit, Phase.generate],  # a failure is recorded, not shrunk
        database=None,
    )
    @given(case=operation.as_strategy(data_generation_method=method))
    def call(case):
        for caller, headers_of in callers.items():
            tally = tallies[caller]
            response = case.call(
                base_url=base_url, session=session, headers=headers_of(), timeout=TIMEOUT_S
            )
            tally.requests += 1
            tally.statuses[response.status_code] += 1
            try:
                case.validate_response(response, checks=CHECKS)
                if response.status_code >= 400:  # every error is JSON {"detail": ...}
                    body = response.json()
                    assert isinstance(body, dict) and "detail" in body, response.text[:200]
            except (AssertionError, ValueError) as exc:
                key = (f"{operation.method.upper()} {operation.path}", type(exc).__name__)
                if key not in tally.failures:
                    example = f"{response.status_code} {case.formatted_path} {_text(exc)}"
                    tally.failures[key] = example
                    print(f"    FAIL as {caller} {key[0]}: {example}", flush=True)

    return call


def fuzz(schema, base_url: str, callers, examples: int, seed: int):
    """Every operation, positive and negative examples, each sent as every caller: the tallies
    per caller, and the (operation, kind) whose examples could not all be generated or sent."""
    tallies = {caller: Tally() for caller in callers}
    generator_errors: dict[tuple[str, str], str] = {}
    session = requests.Session()
    for result in schema.get_all_operations():
        operation = result.ok()
        for method in (DataGenerationMethod.positive, DataGenerationMethod.negative):
            call = _fuzz_test(operation, method, base_url, session, callers, tallies, examples)
            try:
                hypothesis.seed(seed)(call)()
            except (hypothesis.errors.Unsatisfiable, SkipTest):
                pass  # nothing negative can be generated for an operation without inputs
            except Exception as exc:  # the generator's own, or a request that got no answer
                key = (f"{operation.verbose_name} ({method.name})", type(exc).__name__)
                generator_errors[key] = _text(exc)
                print(f"    NOT RUN {key[0]}: {type(exc).__name__} {_text(exc)}", flush=True)
        done = sum(t.requests for t in tallies.values())
        print(f"    {operation.verbose_name}: {done:,d} requests so far", flush=True)
    session.close()
    return tallies, generator_errors


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backend", choices=("sqlite", "postgres"), default="sqlite")
    parser.add_argument(
        "--examples", type=int, default=10, help="per operation, caller and kind (positive/neg.)"
    )
    parser.add_argument("--roles", default=",".join(CALLERS), help="comma-separated callers")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--port", type=int, default=8617)
    parser.add_argument("--json", action="store_true", help="also print the tallies as JSON")
    args = parser.parse_args()
    caller_names = [c for c in args.roles.split(",") if c]
    unknown = set(caller_names) - set(CALLERS)
    if unknown:
        parser.error(f"unknown callers {sorted(unknown)}; choose from {', '.join(CALLERS)}")

    with tempfile.TemporaryDirectory(prefix="ladder-fuzz-") as tmp:
        data_dir = Path(tmp) / "data"
        url, pg_name = _database(args.backend)
        settings = Settings(data_dir=data_dir, database_url=url or None, secret_key=SECRET)
        upgrade(settings.sqlalchemy_url)
        people = seed_world(settings)
        print(f"database migrated and seeded ({args.backend}); starting the server", flush=True)
        log = Path(tmp) / "server.log"
        server = start_server(data_dir, url, args.port, log)
        base_url = f"http://127.0.0.1:{args.port}"
        started = time.monotonic()
        try:
            document = requests.get(f"{base_url}/openapi.json", timeout=300).json()
            schema = schemathesis.from_dict(with_inclusive_bounds(document), base_url=base_url)
            n_ops = len(list(schema.get_all_operations()))
            print(
                f"{args.backend}: {n_ops} operations, up to {args.examples} positive and "
                f"{args.examples} negative examples each, each sent as {', '.join(caller_names)}; "
                "checks: no 5xx, status, content type, body schema"
            )

            def headers_of(caller: str) -> dict[str, str]:
                if caller == "nobody":
                    return {}
                token = create_access_token(settings, *people[caller])
                return {"Authorization": f"Bearer {token}"}

            callers = {caller: functools.partial(headers_of, caller) for caller in caller_names}
            tallies, not_run = fuzz(schema, base_url, callers, args.examples, args.seed)
            for caller, tally in tallies.items():
                statuses = ", ".join(f"{s}: {n}" for s, n in sorted(tally.statuses.items()))
                print(f"  {caller:7s} {tally.requests:6,d} requests, {len(tally.failures)} failing")
                print(f"          ({statuses})")
            alive = health.wait_until_healthy(base_url, timeout=5)
        finally:
            server.terminate()
            server.wait(timeout=20)
            if pg_name:
                with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
                    conn.execute(f'DROP DATABASE IF EXISTS "{pg_name}" WITH (FORCE)')
        server_log = log.read_text(errors="replace")

    total = sum(t.requests for t in tallies.values())
    failures = [(c, k, v) for c, t in tallies.items() for k, v in t.failures.items()]
    tracebacks = server_log.count("Traceback")
    print(
        f"total: {total:,d} requests in {time.monotonic() - started:.0f} s, "
        f"{sum(t.statuses[s] for t in tallies.values() for s in t.statuses if s >= 500):,d} 5xx, "
        f"{len(failures)} failing (caller, operation, check), {tracebacks} tracebacks logged, "
        f"server {'up' if alive else 'DOWN'} afterwards"
    )
    for caller, (operation, check), example in failures:
        print(f"  FAIL {caller} {operation} [{check}]: {example}")
    for (operation, error), text in not_run.items():
        print(f"  cut short (generator or transport): {operation}: {error} {text}")
    if tracebacks:
        print(server_log[server_log.index("Traceback") :][:3000])
    if args.json:
        print(
            json.dumps(
                {
                    c: {
                        "requests": t.requests,
                        "statuses": dict(t.statuses),
                        "failures": len(t.failures),
                    }
                    for c, t in tallies.items()
                }
            )
        )
    return 1 if failures or tracebacks or not alive else 0


if __name__ == "__main__":
    sys.exit(main())
