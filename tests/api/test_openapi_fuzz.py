"""Requests generated from the app's own OpenAPI document (schemathesis): no server error, ever,
and every answer as documented.

Bounded to stay quick: a few examples per operation, on SQLite and on PostgreSQL, against a
seeded database, each generated request sent as nobody, a crowd worker, an expert and an admin
(a fresh token each, so a generated sign-out ends only its own). The full fuzz, thousands of
requests against a server process, is benchmarks/fuzz_api.py.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.transports import RequestsTransport
from starlette_testclient import TestClient as ASGIClient

from backend.api.security import create_access_token
from backend.db.labelling import record_programmatic_labels
from backend.db.people import create_person
from backend.db.policies import add_evaluation, add_policy_version, policy_store

MAX_EXAMPLES = 5
# No server error, and every answer is one the document describes: its status, content type and
# body schema (GET /world once answered a signed-out caller with an undocumented 401).
CHECKS = (
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
)
CALLERS = ("nobody", "crowd", "expert", "admin")
# FastAPI writes OpenAPI 3.1, which schemathesis 3 supports behind this switch.
schemathesis.experimental.OPEN_API_3_1.enable()


@pytest.fixture
def seeded(world) -> dict[str, Callable[[], dict[str, str]]]:
    """A run with roll-outs, labels, a policy and an evaluation; caller -> fresh headers."""
    run_id = world.run()
    world.rollout(run_id, "crowd", n=5)
    rollout_id, _ = world.rollout(run_id, None, n=5, seed=1)
    with world.db.session() as session:
        record_programmatic_labels(session, run_id, rollout_id, "analytical", [[0.0] * 4] * 5, "k")
        add_policy_version(
            session, run_id, "analytical", 0, b"w", policy_store(world.settings.policies_dir)
        )
        add_evaluation(session, run_id, 1, [0, 1, 2])
        people = {
            role: create_person(session, f"fuzz-{role}", "fuzzing password", role, world.settings)
            for role in CALLERS[1:]
        }
        people = {role: (p.id, p.username, p.role) for role, p in people.items()}

    def headers(role: str) -> dict[str, str]:
        token = create_access_token(world.settings, *people[role])
        return {"Authorization": f"Bearer {token}"}

    return {"nobody": dict, **{role: functools.partial(headers, role) for role in people}}


@pytest.fixture
def api_schema(app, seeded):
    return schemathesis.from_asgi("/openapi.json", app)


@pytest.fixture
def asgi_session(app) -> Iterator[ASGIClient]:
    """One requests-style client for the whole test (Case.call_asgi starts the app's lifespan
    afresh for every request)."""
    with ASGIClient(app) as client:
        yield client


schema = schemathesis.from_pytest_fixture("api_schema")
# Applied outside schemathesis's parametrize as well as inside: its per-operation subtests take
# their health checks from the outer settings (the labels body, with its optional `unsure`,
# failed filter_too_much with the inner ones alone).
SETTINGS = settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
)


@SETTINGS
@schema.parametrize()
@SETTINGS
def test_no_generated_request_gets_a_server_error(case, seeded, asgi_session):
    for caller in CALLERS:
        response = RequestsTransport().send(
            case, session=asgi_session, base_url="http://testserver", headers=seeded[caller]()
        )
        case.validate_response(response, checks=CHECKS)
        if response.status_code >= 400:  # every error is JSON {"detail": ...}
            assert response.headers["content-type"].startswith("application/json"), caller
            assert "detail" in response.json(), (caller, response.text)
