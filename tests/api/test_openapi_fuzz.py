"""Requests generated from the app's own OpenAPI document (schemathesis): no server error, ever.

Bounded to stay quick: a few examples per operation, on SQLite and on PostgreSQL, as an admin
(so generated requests reach the handlers, not just the auth check) against a seeded database.
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error

from backend.db.labelling import record_programmatic_labels
from backend.db.policies import add_evaluation, add_policy_version, policy_store

MAX_EXAMPLES = 8
# FastAPI writes OpenAPI 3.1, which schemathesis 3 supports behind this switch.
schemathesis.experimental.OPEN_API_3_1.enable()


@pytest.fixture
def seeded(world) -> dict[str, str]:
    """A run with roll-outs, labels, a policy and an evaluation; returns admin headers."""
    run_id = world.run()
    world.rollout(run_id, "crowd", n=5)
    rollout_id, _ = world.rollout(run_id, None, n=5, seed=1)
    with world.db.session() as session:
        record_programmatic_labels(session, run_id, rollout_id, "analytical", [[0.0] * 4] * 5, "k")
        add_policy_version(
            session, run_id, "analytical", 0, b"w", policy_store(world.settings.policies_dir)
        )
        add_evaluation(session, run_id, 1, [0, 1, 2])
    return world.user("admin")


@pytest.fixture
def api_schema(app, seeded):
    return schemathesis.from_asgi("/openapi.json", app)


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
def test_no_generated_request_gets_a_server_error(case, seeded):
    response = case.call_asgi(headers=seeded)
    case.validate_response(response, checks=(not_a_server_error,))
    if response.status_code >= 400:  # every error is JSON {"detail": ...}
        assert response.headers["content-type"].startswith("application/json"), response.text
        assert "detail" in response.json()
