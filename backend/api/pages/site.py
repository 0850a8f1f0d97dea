"""The pages outside the admin console: sign-in, sign-out, the start page, labelling, the person's
history, the tutorial and the admin dashboard (backend.api.pages.rendering renders them).

The sign-in form cannot use the session's CSRF token (there is no session yet), so it uses a
double-submit token: a random nonce in a short-lived cookie and its HMAC in the form.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from typing import Annotated

from fastapi import APIRouter, Form, HTTPException, Request, status
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from backend.api.deps import DatabaseDep, SettingsDep
from backend.api.pages import marketplace
from backend.api.pages.rendering import (
    forbidden,
    page_user,
    render,
    secure_headers,
    templates,
    timings,
    to_login,
)
from backend.api.security import (
    CSRF_FORM_FIELD,
    SESSION_COOKIE,
    LoginThrottle,
    Principal,
    check_csrf,
    clear_session_cookie,
    client_ip,
    decode_access_token,
    issue_session_cookie,
    revoke_token,
)
from backend.db.history import tutorial_progress
from backend.db.models import Role
from backend.db.people import authenticate
from backend.settings import Settings

LOGIN_CSRF_COOKIE = "ladder_login_csrf"
LOGIN_CSRF_MAX_AGE = 3600

router = APIRouter(include_in_schema=False)


def safe_next(target: str | None, user_role: str | None = None) -> str:
    """A local path to go to after signing in (never another site)."""
    if target and target.startswith("/") and not target.startswith("//") and "\\" not in target:
        return target
    return "/admin" if user_role == Role.admin else "/"


# --- sign-in CSRF (double submit) ----------------------------------------------------------------


def _login_csrf(settings: Settings, nonce: str) -> str:
    return hmac.new(
        settings.secret.encode(), b"login:" + nonce.encode(), hashlib.sha256
    ).hexdigest()


def _login_page(
    request: Request,
    *,
    error: str = "",
    notice: str = "",
    username: str = "",
    next_path: str = "",
    status_code: int = 200,
) -> HTMLResponse:
    settings: Settings = request.app.state.settings
    nonce = secrets.token_urlsafe(24)
    response = templates.TemplateResponse(
        request,
        "login.html",
        {
            "user": None,
            "nav": [],
            "active": "login",
            "csrf_token": _login_csrf(settings, nonce),
            "error": error,
            "notice": notice,
            "username": username,
            "next": next_path,
        },
        status_code=status_code,
    )
    response.set_cookie(
        LOGIN_CSRF_COOKIE,
        nonce,
        max_age=LOGIN_CSRF_MAX_AGE,
        httponly=True,
        samesite="strict",
        secure=settings.cookie_secure,
        path="/login",
    )
    return secure_headers(response)


def _throttle(request: Request, settings: Settings) -> LoginThrottle:
    throttle = getattr(request.app.state, "login_throttle", None)
    if throttle is None:
        throttle = request.app.state.login_throttle = LoginThrottle.from_settings(settings)
    return throttle


# --- routes -------------------------------------------------------------------------------------


@router.get("/login", response_class=HTMLResponse)
def login_form(request: Request, next: str = "", notice: str = "") -> Response:
    user = page_user(request)
    if user is not None:
        return RedirectResponse(safe_next(next, user.role), status.HTTP_303_SEE_OTHER)
    notices = {
        "signed-out": "You are signed out.",
        "session-ended": "Your session ended, so you were signed out. Sign in again to go on "
        "where you were; a labelling draft is kept in this browser.",
    }
    return _login_page(request, next_path=next, notice=notices.get(notice, ""))


@router.post("/login", response_class=HTMLResponse)
def login(
    request: Request,
    db: DatabaseDep,
    settings: SettingsDep,
    username: Annotated[str, Form(max_length=256)] = "",
    password: Annotated[str, Form(max_length=1024)] = "",
    csrf_token: Annotated[str, Form(alias=CSRF_FORM_FIELD, max_length=256)] = "",
    next: Annotated[str, Form(max_length=2048)] = "",
) -> Response:
    nonce = request.cookies.get(LOGIN_CSRF_COOKIE, "")
    if (
        not nonce
        or not csrf_token
        or not hmac.compare_digest(_login_csrf(settings, nonce), csrf_token)
    ):
        return _login_page(
            request,
            error=(
                "This sign-in form was not sent from this site or has expired; it was "
                "refused. Please try again."
            ),
            username=username,
            next_path=next,
            status_code=status.HTTP_403_FORBIDDEN,
        )
    if not username or not password:
        return _login_page(
            request,
            error="Enter your username and password.",
            username=username,
            next_path=next,
            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
        )
    throttle = _throttle(request, settings)
    ip = client_ip(request)
    wait = throttle.retry_after(username, ip)
    if wait > 0:
        return _login_page(
            request,
            error=f"Too many failed sign-ins. Try again in {int(wait) + 1} seconds.",
            username=username,
            next_path=next,
            status_code=status.HTTP_429_TOO_MANY_REQUESTS,
        )
    with db.session(write=False) as session:
        person = authenticate(session, username, password, settings)
        principal = None if person is None else Principal(person.id, person.username, person.role)
    if principal is None:
        throttle.failed(username, ip)
        return _login_page(
            request,
            error="That username and password do not match an account.",
            username=username,
            next_path=next,
            status_code=status.HTTP_401_UNAUTHORIZED,
        )
    throttle.succeeded(username, ip)
    response = RedirectResponse(safe_next(next, principal.role), status.HTTP_303_SEE_OTHER)
    issue_session_cookie(settings, response, principal)
    response.delete_cookie(LOGIN_CSRF_COOKIE, path="/login")
    return response


@router.get("/logout", response_class=HTMLResponse)
def logout_form(request: Request) -> Response:
    user = page_user(request)
    if user is None:
        return RedirectResponse("/login", status.HTTP_303_SEE_OTHER)
    return render(request, "logout.html", user)


@router.post("/logout")
def logout(
    request: Request,
    settings: SettingsDep,
    db: DatabaseDep,
    csrf_token: Annotated[str, Form(alias=CSRF_FORM_FIELD, max_length=256)] = "",
) -> Response:
    cookie = request.cookies.get(SESSION_COOKIE)
    if cookie:
        check_csrf(settings, request, csrf_token)  # 403 without this session's token
        # Revoked, not only cleared: a copy of the cookie (another tab's, a stolen one) must stop
        # working too, in every server process. An expired or forged cookie signs nobody in.
        try:
            subject = decode_access_token(settings, cookie)
        except HTTPException:
            subject = None
        if subject is not None and page_user(request) is not None:
            revoke_token(db, subject, int(subject))
    response = RedirectResponse("/login?notice=signed-out", status.HTTP_303_SEE_OTHER)
    clear_session_cookie(response)
    return response


@router.get("/", response_class=HTMLResponse)
def home(request: Request) -> Response:
    user = page_user(request)
    if user is None:
        return to_login(request)
    return render(request, "home.html", user, active="home")


@router.get("/label", response_class=HTMLResponse)
def label_page(request: Request) -> Response:
    if marketplace.is_marketplace_request(request):  # MTurk's or Prolific's link
        return marketplace.label_page(request)
    user = page_user(request)
    if user is None:
        return to_login(request)
    if user.tier is None:
        return forbidden(request, user, "Labelling is for crowd workers and experts.")
    settings: Settings = request.app.state.settings
    tutorial = None  # (answered, total) while the tutorial must come first
    if settings.require_tutorial:
        with request.app.state.db.session(write=False) as session:
            answered, total = tutorial_progress(session, user.id)
        if not (total > 0 and answered >= total):
            tutorial = (answered, total)
    t = timings(request)
    return render(
        request,
        "label.html",
        user,
        active="label",
        tier=user.tier,
        poll_ms=t["poll_ms"],
        renew_ms=t["renew_ms"],
        tutorial_first=tutorial,
    )


@router.get("/history", response_class=HTMLResponse)
def history_page(request: Request) -> Response:
    user = page_user(request)
    if user is None:
        return to_login(request)
    return render(request, "history.html", user, active="history")


@router.get("/tutorial", response_class=HTMLResponse)
def tutorial_page(request: Request) -> Response:
    user = page_user(request)
    if user is None:
        return to_login(request)
    return render(request, "tutorial.html", user, active="tutorial")


@router.get("/admin", response_class=HTMLResponse)
def admin_page(request: Request) -> Response:
    user = page_user(request)
    if user is None:
        return to_login(request)
    if user.role != Role.admin:
        return forbidden(request, user, "The dashboard is for admins.")
    return render(
        request, "admin.html", user, active="admin", refresh_ms=timings(request)["refresh_ms"]
    )
