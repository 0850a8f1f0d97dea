"""The authorisation matrix (issue 12, build item 4), generated from the app's OpenAPI document.

Every documented operation is called as every role, with no token, an expired token, a disabled
account's token and a signed-out token. Who may call an operation is read from the dependencies
that guard its route (`get_current_user` signs in, `require_role(...)` narrows the roles), never
from a list in this file, so a new endpoint is covered, and checked, without editing the test.
Only PUBLIC (no sign-in at all) is written down, and an unguarded operation not on it fails.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import jwt
import pytest
from fastapi import FastAPI, routing
from fastapi.openapi.utils import _get_api_route_for_openapi

from backend.api.deps import get_current_user, require_role
from backend.api.security import ALGORITHM, create_access_token
from backend.db.models import Role
from backend.db.people import create_person

# Operations anyone may call, signed in or not: the only hand-written part of the matrix.
PUBLIC = frozenset({("GET", "/api/v1/health"), ("POST", "/api/v1/auth/token"), ("GET", "/metrics")})
# Kinds of caller that must be refused as not signed in, whatever the operation.
SIGNED_OUT = ("no token", "expired token", "disabled account", "signed-out token")
PASSWORD = "correct horse battery"


@dataclass(frozen=True)
class Operation:
    method: str
    path: str
    spec: dict[str, Any]
    roles: frozenset[str] | None  # None: public


def _calls(dependant) -> Iterator[Callable]:
    for sub in dependant.dependencies:
        yield sub.call
        yield from _calls(sub)


_ROLE_CHECK = require_role("admin").__code__  # every require_role(...) shares this code


def allowed_roles(dependant) -> frozenset[str] | None:
    """The roles a route's dependencies let through; None if nothing asks who is calling."""
    calls = list(_calls(dependant))
    if get_current_user not in calls:
        return None
    roles = set(Role)
    for call in calls:
        if getattr(call, "__code__", None) is _ROLE_CHECK:
            roles &= set(inspect.getclosurevars(call).nonlocals["roles"])
    return frozenset(roles)


def operations(app: FastAPI) -> list[Operation]:
    """Every operation of the OpenAPI document, with the roles its route's guards allow."""
    guards: dict[tuple[str, str], frozenset[str] | None] = {}
    for context in routing.iter_route_contexts(app.routes):
        route = _get_api_route_for_openapi(context)
        if route is not None:
            for method in route.methods:
                guards[(method, route.path_format)] = allowed_roles(route.dependant)
    ops = []
    for path, items in app.openapi()["paths"].items():
        for method, spec in items.items():
            ops.append(Operation(method.upper(), path, spec, guards[(method.upper(), path)]))
    return ops


@pytest.fixture
def matrix(world):
    """A run with a policy, a crowd and an expert roll-out each handed out to its labeller, one
    account per role (tokens minted per request, so a sign-out in the matrix ends only its own),
    and the ids that fill path parameters."""
    run_id = world.run()
    _, crowd_frames = world.rollout(run_id, "crowd", n=5)
    world.rollout(run_id, "expert", n=5, seed=1)
    people = {}
    world.policy_version(run_id)
    with world.db.session() as session:
        for name, role in [(r.value, r) for r in Role] + [
            ("disabled_admin", "admin"),
            ("target", "crowd"),
        ]:
            person = create_person(session, f"m_{name}", PASSWORD, role, world.settings)
            people[name] = (person.id, person.username, role)

    def token(name: str) -> dict[str, str]:
        value = create_access_token(world.settings, *people[name])
        return {"Authorization": f"Bearer {value}"}

    assignments = {}
    for role in ("crowd", "expert"):
        r = world.client.post("/api/v1/assignments", headers=token(role))
        assert r.status_code == 201, r.text
        assignments[role] = r.json()["assignment_id"]
    assignments["admin"] = assignments["crowd"]  # admins may read anyone's

    admin = token("admin")
    r = world.client.patch("/api/v1/users/m_disabled_admin", json={"disabled": True}, headers=admin)
    assert r.status_code == 200, r.text

    def signed_out() -> dict[str, str]:
        headers = token("admin")
        assert world.client.post("/api/v1/auth/logout", headers=headers).status_code == 204
        return headers

    admin_id, admin_name, _ = people["admin"]
    now = time.time()
    expired = jwt.encode(
        {"sub": str(admin_id), "name": admin_name, "role": "admin", "iat": now - 7200,
         "exp": int(now - 3600)},
        world.settings.secret,
        algorithm=ALGORITHM,
    )  # fmt: skip
    # Every kind of signed-out caller is an admin: refused even where an admin is allowed.
    callers: dict[str, Callable[[], dict[str, str]]] = {
        "no token": dict,
        "expired token": lambda: {"Authorization": f"Bearer {expired}"},
        "disabled account": lambda: token("disabled_admin"),
        "signed-out token": signed_out,
    }
    for role in Role:
        callers[role] = lambda role=role: token(role)
    ids = {
        "run_id": run_id,
        "frame_id": crowd_frames[0],
        "policy_version": 1,
        "username": "m_target",
        "practice_id": 1,
    }
    return callers, assignments, ids


def _request(op: Operation, caller: str, assignments: dict, ids: dict) -> dict[str, Any]:
    """The request for `op` as `caller`: path parameters filled with real objects' ids (the
    caller's own assignment), required query parameters too, an empty body where one is taken."""
    values = {**ids, "assignment_id": assignments.get(caller, assignments["crowd"])}
    path, params = op.path, {}
    for param in op.spec.get("parameters", []):
        value = values.get(param["name"], 1)  # an unknown id: 1, which a fixture object has
        if param["in"] == "path":
            path = path.replace("{" + param["name"] + "}", str(value))
        elif param["in"] == "query" and param.get("required"):
            params[param["name"]] = value
    kwargs: dict[str, Any] = {"params": params}
    content = op.spec.get("requestBody", {}).get("content", {})
    if "application/json" in content:
        kwargs["json"] = {}
    elif content:
        kwargs["data"] = {}
    return {"method": op.method, "url": path, **kwargs}


def test_every_operation_refuses_whom_its_guards_refuse_and_serves_the_rest(world, matrix):
    callers, assignments, ids = matrix
    ops = operations(world.client.app)
    unguarded = {(op.method, op.path) for op in ops if op.roles is None}
    assert unguarded == PUBLIC & unguarded, f"operations no one guards: {unguarded - PUBLIC}"
    assert len(ops) >= 40 and all(op.roles for op in ops if op.roles is not None)

    wrong = []
    for op in ops:
        for caller, headers_of in callers.items():
            request = _request(op, caller, assignments, ids)
            r = world.client.request(headers=headers_of(), **request)
            code = r.status_code
            if op.roles is None:  # sign-in never matters (/metrics has its own client check)
                ok = code != 401
            elif caller in SIGNED_OUT:
                ok = code == 401
            elif caller in op.roles:
                ok = code not in (401, 403)
            else:
                ok = code == 403
            if code >= 500 or not ok:
                wrong.append(f"{op.method} {request['url']} as {caller}: {code} {r.text[:120]}")
    assert not wrong, "\n".join(wrong)


def test_every_guarded_operation_documents_its_refusals(app):
    """Clients read the document: an operation that needs sign-in lists 401, one that narrows
    the roles lists 403 (GET /world once answered an undocumented 401)."""
    missing = []
    for op in operations(app):
        documented = set(op.spec.get("responses", {}))
        if op.roles is not None and "401" not in documented:
            missing.append(f"{op.method} {op.path}: 401")
        if op.roles is not None and op.roles != frozenset(Role) and "403" not in documented:
            missing.append(f"{op.method} {op.path}: 403")
    assert not missing, "\n".join(missing)
