"""What every page shares: the templates, the navigation, who is signed in, the security headers,
and the redirects to sign-in and the refusal for a role.

Pages are Jinja2 templates (autoescaped) with plain JavaScript that calls the same /api/v1 REST
API every client uses, authenticated by the session cookie (security.issue_session_cookie) with
the page's CSRF token in X-CSRF-Token. Forms carry the token in a hidden `csrf_token` field.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any
from urllib.parse import quote

from fastapi import HTTPException, Request, status
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates

from backend.api.deps import page_principal
from backend.api.security import SESSION_COOKIE, Principal, csrf_token_for, decode_access_token
from backend.db.models import Role, RunStatus
from backend.settings import Settings

FRONTEND_DIR = Path(__file__).resolve().parents[3] / "frontend"
templates = Jinja2Templates(directory=str(FRONTEND_DIR / "templates"))
# Templates compare with the enums, as the code does (`user.role == Role.crowd`).
templates.env.globals.update(Role=Role, RunStatus=RunStatus)

# How often the labelling page asks for work when there is none, renews its lease, and the
# dashboard refreshes, in milliseconds; each can be set by an environment variable
# (LADDER_PAGE_POLL_MS, LADDER_PAGE_RENEW_MS, LADDER_PAGE_REFRESH_MS), e.g. for tests.
DEFAULT_TIMINGS = {"poll_ms": 10_000, "renew_ms": 60_000, "refresh_ms": 5_000}

# Pages are same-origin only: nothing from elsewhere, no inline script, no framing.
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; img-src 'self' data:; script-src 'self'; style-src 'self'; "
    "object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)

NAV_ITEMS: list[dict[str, Any]] = [
    {
        "id": "label",
        "href": "/label",
        "title": "Label",
        "roles": (Role.crowd, Role.expert),
        "blurb": "Correct a roll-out of the robot, frame by frame.",
    },
    {
        "id": "history",
        "href": "/history",
        "title": "My work",
        "roles": (Role.crowd, Role.expert),
        "blurb": "The roll-outs you labelled and what you earned.",
    },
    {
        "id": "tutorial",
        "href": "/tutorial",
        "title": "Tutorial",
        "roles": (Role.crowd, Role.expert, Role.admin),
        "blurb": "Practise on a virtual robot and on frames with known answers.",
    },
    {
        "id": "admin",
        "href": "/admin",
        "title": "Dashboard",
        "roles": (Role.admin,),
        "blurb": "Runs, costs by tier, labels per person, score against cost.",
    },
    {
        "id": "people",
        "href": "/admin/people",
        "title": "People",
        "roles": (Role.admin,),
        "blurb": "Add people, disable or enable them, set their passwords.",
    },
    {
        "id": "review",
        "href": "/admin/review",
        "title": "Review",
        "roles": (Role.admin,),
        "blurb": "Approve or reject people's labels, drawn over their frames.",
    },
    {
        "id": "docs",
        "href": "/docs",
        "title": "API docs",
        "roles": (Role.admin,),
        "blurb": "The REST API's OpenAPI documentation.",
    },
]

# --- who is signed in -------------------------------------------------------------------------


def page_user(request: Request) -> Principal | None:
    """The person signed in by the session cookie, or None (pages redirect instead of 401)."""
    token = request.cookies.get(SESSION_COOKIE)
    if not token:
        return None
    settings: Settings = request.app.state.settings
    try:
        person_id = decode_access_token(settings, token)
    except HTTPException:
        return None
    return page_principal(request.app.state.db, person_id)


def nav_for(user: Principal) -> list[dict[str, Any]]:
    return [item for item in NAV_ITEMS if user.role in item["roles"]]


def timings(request: Request) -> dict[str, int]:
    out = dict(DEFAULT_TIMINGS)
    for name in out:
        value = os.environ.get(f"LADDER_PAGE_{name.upper()}")
        if value:
            try:
                out[name] = max(100, int(value))
            except ValueError:
                raise ValueError(
                    f"LADDER_PAGE_{name.upper()} must be milliseconds, got {value!r}"
                ) from None
    return out


def render(
    request: Request,
    template: str,
    user: Principal | None,
    *,
    active: str = "",
    status_code: int = 200,
    **context: Any,
) -> HTMLResponse:
    token = request.cookies.get(SESSION_COOKIE)
    csrf = csrf_token_for(request.app.state.settings, token) if user and token else ""
    response = templates.TemplateResponse(
        request,
        template,
        {
            "user": user,
            "nav": nav_for(user) if user else [],
            "active": active,
            "csrf_token": csrf,
            **context,
        },
        status_code=status_code,
    )
    secure_headers(response)
    return response


def secure_headers(response: Response) -> Response:
    response.headers["Content-Security-Policy"] = CONTENT_SECURITY_POLICY
    response.headers["X-Content-Type-Options"] = "nosniff"
    response.headers["Referrer-Policy"] = "same-origin"
    response.headers["Cache-Control"] = "no-store"
    return response


def to_login(request: Request) -> RedirectResponse:
    target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
    # A session cookie that no longer signs in: the session ended (expired, signed out elsewhere).
    notice = "&notice=session-ended" if request.cookies.get(SESSION_COOKIE) else ""
    return RedirectResponse(f"/login?next={quote(target)}{notice}", status.HTTP_303_SEE_OTHER)


def forbidden(request: Request, user: Principal, what: str) -> HTMLResponse:
    return render(
        request,
        "error.html",
        user,
        status_code=status.HTTP_403_FORBIDDEN,
        title="Not for your role",
        message=f"{what} You are signed in as {user.role}.",
    )
