"""Typed dependencies: route signatures read as their own documentation.

`DatabaseDep` gives the process's Database; routes open their own unit of work with
`with db.session() as session:` (commit happens before the response is built) or
`db.session(write=False)` for reads. `CurrentUser` accepts a bearer token or the session cookie
(with the CSRF check on state-changing requests); `AdminUser` and `LabellerUser` add role checks.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import OAuth2PasswordBearer
from sqlalchemy import Connection
from sqlalchemy.orm import Session

from backend.api.security import (
    CSRF_HEADER,
    SAFE_METHODS,
    SESSION_COOKIE,
    Principal,
    TokenSubject,
    check_csrf,
    decode_access_token,
    unauthorized,
)
from backend.api.transactions import read_transaction
from backend.db.frames import FrameStore
from backend.db.labelling import get_assignment
from backend.db.models import Assignment, Role
from backend.db.session import Database, statement
from backend.settings import Settings

TOKEN_URL = "/api/v1/auth/token"
oauth2_scheme = OAuth2PasswordBearer(tokenUrl=TOKEN_URL, auto_error=False)


# Dependencies that do no I/O are `async def`: FastAPI runs plain `def` dependencies in the
# thread pool, and a thread hop per dependency costs more than the work itself.


async def get_database(request: Request) -> Database:
    return request.app.state.db


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_frame_store(request: Request) -> FrameStore:
    return request.app.state.frame_store


DatabaseDep = Annotated[Database, Depends(get_database)]
SettingsDep = Annotated[Settings, Depends(get_app_settings)]
FrameStoreDep = Annotated[FrameStore, Depends(get_frame_store)]


# One indexed lookup per request: the account, and whether this token was signed out. Not
# cached, so a sign-out, a disable or a password change acts from the next request on, in every
# server process.
_TOKEN_SQL = statement(
    "SELECT p.id, p.username, p.role, p.disabled, p.tokens_valid_after,"
    " EXISTS (SELECT 1 FROM revoked_tokens r WHERE r.token_hash = :token_hash)"
    " FROM people p WHERE p.id = :person_id",
    columns="id username role disabled tokens_valid_after revoked",
)


def token_principal(connection: Connection, subject: TokenSubject) -> Principal:
    """The signed-in person of a verified token, if the token still counts: HTTP 401 for an
    account that is gone or disabled, a signed-out token, or one issued before the account's
    password changed."""
    row = connection.execute(
        _TOKEN_SQL, {"token_hash": subject.token_hash, "person_id": int(subject)}
    ).fetchone()
    if row is None:
        raise unauthorized("this account no longer exists")
    person_id, username, role, disabled, valid_after, revoked = row
    if disabled:
        raise unauthorized("this account is disabled")
    if revoked:
        raise unauthorized("signed out; sign in again")
    if subject.issued_at < valid_after:
        raise unauthorized("token revoked (password changed or account disabled); sign in again")
    return Principal(person_id, username, role)


def page_principal(db: Database, subject: TokenSubject) -> Principal | None:
    """The person a page's verified session token signs in, checked as API requests are
    (token_principal, never cached, so revoking acts at once); None if it does not count."""
    with db.connection(write=False) as connection:
        try:
            return token_principal(connection, subject)
        except HTTPException:
            return None


async def get_current_user(
    request: Request, token: Annotated[str | None, Depends(oauth2_scheme)]
) -> Principal:
    """The signed-in person: by bearer token, else by session cookie (+ CSRF check). 401 if
    none, or if the token was revoked (token_principal)."""
    # The app's state read directly rather than as dependencies: every request solves this one.
    db: Database = request.app.state.db
    settings: Settings = request.app.state.settings
    via_cookie = False
    if token is None:
        token = request.cookies.get(SESSION_COOKIE)
        if not token:
            raise unauthorized()
        via_cookie = True
    subject = decode_access_token(settings, token)
    if via_cookie and request.method not in SAFE_METHODS:
        check_csrf(settings, request, request.headers.get(CSRF_HEADER))
    principal = await read_transaction(db, functools.partial(token_principal, subject=subject))
    request.state.token_subject = subject  # for POST /auth/logout
    if via_cookie:
        principal = Principal(principal.id, principal.username, principal.role, via_cookie=True)
    return principal


CurrentUser = Annotated[Principal, Depends(get_current_user)]


def require_role(*roles: str) -> Callable[[Principal], Principal]:
    async def dependency(user: CurrentUser) -> Principal:
        if user.role not in roles:
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                detail=f"this needs the role {' or '.join(roles)}; you are {user.role}",
            )
        return user

    return dependency


AdminUser = Annotated[Principal, Depends(require_role(Role.admin))]
LabellerUser = Annotated[Principal, Depends(require_role(Role.crowd, Role.expert, Role.admin))]


def readable_assignment(session: Session, assignment_id: str, user: Principal) -> Assignment:
    """The assignment, if `user` holds it or is an admin: NotFound for an unknown id, 403 else."""
    assignment = get_assignment(session, assignment_id)
    if assignment.person_id != user.id and user.role != Role.admin:
        raise HTTPException(status.HTTP_403_FORBIDDEN, detail="this is someone else's assignment")
    return assignment
