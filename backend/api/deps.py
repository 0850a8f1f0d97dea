"""Typed dependencies: route signatures read as their own documentation.

`DatabaseDep` gives the process's Database; routes open their own unit of work with
`with db.session() as session:` (commit happens before the response is built) or
`db.session(write=False)` for reads. `CurrentUser` accepts a bearer token or the session cookie
(with the CSRF check on state-changing requests); `AdminUser` and `LabellerUser` add role checks.
"""

from __future__ import annotations

import functools
import threading
import time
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
    check_csrf,
    decode_access_token,
    unauthorized,
)
from backend.api.transactions import read_transaction
from backend.db.frames import FrameStore
from backend.db.labelling import get_assignment
from backend.db.models import Assignment
from backend.db.session import Database, run_sql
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


class PeopleCache:
    """id -> Principal for a few seconds, so a burst of requests (frames) costs one lookup.

    Accounts are never deleted and roles never change through the API, so the only staleness
    is bounded by the TTL.
    """

    def __init__(self, ttl_s: float = 10.0, max_size: int = 10_000):
        self.ttl_s = ttl_s
        self.max_size = max_size
        self._entries: dict[int, tuple[float, Principal]] = {}
        self._lock = threading.Lock()

    def peek(self, person_id: int) -> Principal | None:
        """The cached principal if fresh, without touching the database."""
        hit = self._entries.get(person_id)
        return hit[1] if hit is not None and hit[0] > time.monotonic() else None

    def get(self, db: Database, person_id: int) -> Principal | None:
        """The principal (None: no such account), from the cache or the database."""
        hit = self.peek(person_id)
        if hit is not None:
            return hit
        with db.connection(write=False) as connection:
            return self.load(connection, person_id)

    def load(self, connection: Connection, person_id: int) -> Principal | None:
        """Read the account and cache it."""
        now = time.monotonic()
        row = run_sql(
            connection, "SELECT id, username, role FROM people WHERE id = ?", (person_id,)
        ).fetchone()
        if row is None:
            return None
        principal = Principal(*row)
        with self._lock:
            if len(self._entries) >= self.max_size:
                self._entries.clear()
            self._entries[person_id] = (now + self.ttl_s, principal)
        return principal


async def get_current_user(
    request: Request, token: Annotated[str | None, Depends(oauth2_scheme)]
) -> Principal:
    """The signed-in person: by bearer token, else by session cookie (+ CSRF check). 401 if none."""
    # The app's state read directly rather than as dependencies: every request solves this one.
    db: Database = request.app.state.db
    settings: Settings = request.app.state.settings
    via_cookie = False
    if token is None:
        token = request.cookies.get(SESSION_COOKIE)
        if not token:
            raise unauthorized()
        via_cookie = True
    person_id = decode_access_token(settings, token)
    if via_cookie and request.method not in SAFE_METHODS:
        check_csrf(settings, request, request.headers.get(CSRF_HEADER))
    cache: PeopleCache = request.app.state.people_cache
    principal = cache.peek(person_id)
    if principal is None:
        principal = await read_transaction(db, functools.partial(cache.load, person_id=person_id))
    if principal is None:
        raise unauthorized("this account no longer exists")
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


AdminUser = Annotated[Principal, Depends(require_role("admin"))]
LabellerUser = Annotated[Principal, Depends(require_role("crowd", "expert", "admin"))]


def readable_assignment(session: Session, assignment_id: str, user: Principal) -> Assignment:
    """The assignment, if `user` holds it or is an admin: NotFound for an unknown id, 403 else."""
    assignment = get_assignment(session, assignment_id)
    if assignment.person_id != user.id and user.role != "admin":
        raise HTTPException(status.HTTP_403_FORBIDDEN, detail="this is someone else's assignment")
    return assignment
