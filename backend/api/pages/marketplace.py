"""The labelling page opened from a crowd marketplace: MTurk's ExternalQuestion, Prolific's study.

`/label` with a marketplace's parameters comes here (site.label_page): the parameters are
checked (backend.db.marketplaces.parse_request), and a refused link gets a page that says why
and leases nothing. MTurk's preview (assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE) shows the task and
its instructions, signs no one in and leases nothing. Otherwise the worker is signed in as the
crowd person bound to their marketplace id (made on the first visit; no password) and the
labelling page opens on their marketplace session: it leases and submits as usual, then posts
MTurk's form back to turkSubmitTo/mturk/externalSubmit, or goes to Prolific's completion URL
(backend/api/routers/marketplace.py).

MTurk shows the page in a frame of its own sites, so these pages may be framed by them (and by a
stand-in the settings name), and the form may post there; over https the session cookie is
SameSite=None and Partitioned, as a cookie in another site's frame must be.
"""

from __future__ import annotations

from typing import Any

from fastapi import Request, status
from fastapi.responses import HTMLResponse, Response

from backend.api.pages.rendering import render, timings
from backend.api.security import (
    SESSION_COOKIE,
    Principal,
    create_access_token,
    csrf_token_for,
)
from backend.db.history import tutorial_progress
from backend.db.marketplaces import (
    MTURK_FRAME_ORIGINS,
    MTURK_PARAMS,
    MTURK_SUBMIT_PATH,
    PROLIFIC_PARAMS,
    MarketplaceRequest,
    Refused,
    check_run,
    completion_code,
    marketplace_of,
    marketplace_person,
    open_session,
    parse_request,
    submitted_assignment,
)
from backend.settings import Settings

MARKETPLACE_NAMES = {"mturk": "Amazon Mechanical Turk", "prolific": "Prolific"}


def is_marketplace_request(request: Request) -> bool:
    return marketplace_of(dict(request.query_params)) is not None


def _policy(settings: Settings, marketplace: str | None, submit_to: str | None) -> str:
    """The pages' Content-Security-Policy, opened for MTurk: framed by its sites, posting to
    its turkSubmitTo."""
    frame = "'none'"
    form = "'self'"
    if marketplace == "mturk":
        frame = " ".join((*MTURK_FRAME_ORIGINS, *settings.extra_submit_origins))
        if submit_to:
            form = f"'self' {submit_to}"
    return (
        "default-src 'self'; img-src 'self' data:; script-src 'self'; style-src 'self'; "
        f"object-src 'none'; base-uri 'none'; form-action {form}; frame-ancestors {frame}"
    )


def _page(
    request: Request,
    template: str,
    user: Principal | None,
    kind: str | None,
    submit_to: str | None = None,
    *,
    status_code: int = 200,
    **context: Any,
) -> HTMLResponse:
    """A page of a marketplace's worker: no navigation, framed and posting as `kind` allows."""
    settings: Settings = request.app.state.settings
    response = render(request, template, user, status_code=status_code, nav=[], **context)
    response.headers["Content-Security-Policy"] = _policy(settings, kind, submit_to)
    return response


def refused(request: Request, marketplace: str | None, reason: str) -> HTMLResponse:
    """The page for a link that cannot be used: why, and nothing leased."""
    name = MARKETPLACE_NAMES.get(marketplace or "", "the marketplace")
    return _page(
        request,
        "marketplace_refused.html",
        None,
        marketplace,
        status_code=status.HTTP_400_BAD_REQUEST,
        title="This link cannot be used",
        reason=reason,
        marketplace_name=name,
        mturk=marketplace == "mturk",
    )


def _set_session_cookie(request: Request, response: Response, token: str) -> None:
    """The session cookie. Over https it works in MTurk's frame (SameSite=None, Secure,
    Partitioned); over http it is the usual Lax one."""
    settings: Settings = request.app.state.settings
    secure = settings.cookie_secure or request.url.scheme == "https"
    response.set_cookie(
        SESSION_COOKIE,
        token,
        max_age=int(settings.access_token_minutes * 60),
        httponly=True,
        samesite="none" if secure else "lax",
        secure=secure,
        partitioned=secure,
        path="/",
    )


def _repeated(request: Request) -> str | None:
    for name in (*MTURK_PARAMS, *PROLIFIC_PARAMS, "run"):
        if len(request.query_params.getlist(name)) > 1:
            return name
    return None


def label_page(request: Request) -> Response:
    """/label opened by a marketplace: refused, MTurk's preview, or the worker's labelling."""
    settings: Settings = request.app.state.settings
    params = dict(request.query_params)
    marketplace = marketplace_of(params)
    repeated = _repeated(request)
    if repeated is not None:
        return refused(request, marketplace, f"the link gives {repeated} more than once")
    try:
        wanted: MarketplaceRequest = parse_request(params, settings.extra_submit_origins)
        with request.app.state.db.session() as session:
            run = check_run(session, wanted.run_id)
            if wanted.preview:
                return _page(
                    request,
                    "marketplace_preview.html",
                    None,
                    "mturk",
                    run_name=run.name,
                    marketplace_name=MARKETPLACE_NAMES["mturk"],
                )
            if wanted.marketplace == "prolific" and not completion_code(
                session, run.id, settings.prolific_completion_code
            ):
                raise Refused(
                    f"run {run.id} has no Prolific completion code yet, so your work could not be "
                    "reported back to Prolific; tell the researcher (ladder marketplace configure)"
                )
            assert wanted.worker_id is not None  # parse_request: only a preview has none
            person = marketplace_person(session, wanted.marketplace, wanted.worker_id)
            if person.disabled:
                raise Refused("your account here is disabled; contact the requester")
            found = open_session(session, wanted, person)
            principal = Principal(person.id, person.username, person.role)
            done = submitted_assignment(session, found)
            session_id, submit_to = found.id, found.submit_to
            session.flush()
        tutorial = None
        if settings.require_tutorial:
            with request.app.state.db.session(write=False) as session:
                answered, total = tutorial_progress(session, principal.id)
            if not (total > 0 and answered >= total):
                tutorial = (answered, total)
    except Refused as exc:
        return refused(request, marketplace, str(exc))
    t = timings(request)
    market = {
        "kind": wanted.marketplace,
        "name": MARKETPLACE_NAMES[wanted.marketplace],
        "session_id": session_id,
        "external_id": wanted.external_id,
        "action": f"{submit_to}{MTURK_SUBMIT_PATH}" if submit_to else "",
        "done": done is not None,
    }
    # Signed in by this answer: the page's CSRF token is the new session cookie's.
    token = create_access_token(settings, principal.id, principal.username, principal.role)
    response = _page(
        request,
        "label.html",
        principal,
        wanted.marketplace,
        submit_to,
        active="label",
        tier="crowd",
        poll_ms=t["poll_ms"],
        renew_ms=t["renew_ms"],
        tutorial_first=tutorial,
        marketplace=market,
        csrf_token=csrf_token_for(settings, token),
    )
    _set_session_cookie(request, response, token)
    return response
