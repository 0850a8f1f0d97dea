"""Authentication: bearer tokens, the browser session cookie, CSRF tokens, login throttling.

One token format serves both REST clients and browsers: a PyJWT HS256 token with the person's
id, name and role and an expiry. REST clients send it as `Authorization: Bearer ...`; the pages
put the same kind of token in the HttpOnly cookie SESSION_COOKIE (issue_session_cookie). A
state-changing request authenticated by the cookie must carry the header X-CSRF-Token (or, for
plain HTML forms, the form field `csrf_token` checked by the page itself with check_csrf), whose
value is csrf_token_for(<cookie value>): an HMAC of the session token, so nothing is stored.

Login throttling is counted in the database (shared by every server process), per (username,
client IP) and per client IP (LoginThrottle); password hashing is bounded per process
(HashLimiter).
"""

from __future__ import annotations

import hashlib
import hmac
import math
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from typing import TypeVar

import anyio
import anyio.to_thread
import jwt
from cachetools import TLRUCache
from fastapi import HTTPException, Request, Response, status

from backend import metrics
from backend.api.schemas import MAX_ID
from backend.db import throttle
from backend.db.base import utcnow
from backend.db.models import ROLE_TIER
from backend.db.people import MAX_PASSWORD_LENGTH, USERNAME_PATTERN, authenticate
from backend.db.session import Database
from backend.settings import Settings

ALGORITHM = "HS256"
SESSION_COOKIE = "ladder_session"
CSRF_HEADER = "X-CSRF-Token"
CSRF_FORM_FIELD = "csrf_token"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
T = TypeVar("T")


@dataclass(frozen=True)
class Principal:
    """The signed-in person, as the API sees them."""

    id: int
    username: str
    role: str
    via_cookie: bool = False

    @property
    def tier(self) -> str | None:
        """The human tier this person's labels count for (None for admins)."""
        return ROLE_TIER.get(self.role)


def create_access_token(settings: Settings, person_id: int, username: str, role: str) -> str:
    now = utcnow()
    claims = {
        "sub": str(person_id),
        "name": username,
        "role": role,
        # To the microsecond: a token issued just after a password change must outlive it
        # (people.tokens_valid_after), one from just before must not.
        "iat": now.timestamp(),
        "exp": int((now + timedelta(minutes=settings.access_token_minutes)).timestamp()),
    }
    return jwt.encode(claims, settings.secret, algorithm=ALGORITHM)


class TokenSubject(int):
    """The person id of a verified token (an int), with what revocation checks need: when it
    was issued, when it expires, and its digest (the key of a signed-out token)."""

    issued_at: float
    expires_at: float
    token_hash: str

    def __new__(cls, person_id: int, issued_at: float, expires_at: float, token_hash: str):
        subject = super().__new__(cls, person_id)
        subject.issued_at = issued_at
        subject.expires_at = expires_at
        subject.token_hash = token_hash
        return subject


def token_digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


# Tokens already verified: (secret, token) -> subject, each until its token expires. A token
# string is its own signature, so a hit saves an HMAC and a JSON parse on every request.
# (Whether the token was revoked since is asked of the database on every request: deps.)
_verified: TLRUCache[tuple[str, str], TokenSubject] = TLRUCache(
    maxsize=10_000, ttu=lambda _key, subject, _now: subject.expires_at, timer=time.time
)
_verified_lock = threading.Lock()  # cachetools' caches are not thread-safe


def decode_access_token(settings: Settings, token: str) -> TokenSubject:
    """The person id in a valid, unexpired token (a TokenSubject); HTTP 401 otherwise.

    Signature and expiry only: revocation (sign-out, password change, disabled account) is
    deps.check_token_current's, on every request."""
    key = (settings.secret, token)  # per secret: two apps in one process never share verdicts
    with _verified_lock:
        hit = _verified.get(key)
    if hit is not None:
        return hit
    try:
        claims = jwt.decode(
            token, settings.secret, algorithms=[ALGORITHM], options={"require": ["exp", "sub"]}
        )
        person_id = int(claims["sub"])
        if not 1 <= person_id <= MAX_ID:  # ids are 32-bit: a bigger one cannot name anyone
            raise ValueError("subject out of range")
        issued_at = claims.get("iat", 0.0)
        if isinstance(issued_at, bool) or not isinstance(issued_at, int | float):
            raise ValueError("iat is not a number")
        subject = TokenSubject(
            person_id, float(issued_at), float(claims["exp"]), token_digest(token)
        )
        with _verified_lock:
            _verified[key] = subject
        return subject
    except jwt.ExpiredSignatureError:
        raise unauthorized("token expired; sign in again") from None
    except (jwt.InvalidTokenError, ValueError, TypeError, OverflowError):
        raise unauthorized("invalid token") from None


def revoke_token(db: Database, subject: TokenSubject, person_id: int) -> None:
    """Sign a verified token out: refused from the next request on, in every process (the
    pages' POST /logout can call this with decode_access_token(settings, cookie))."""
    from sqlalchemy import delete

    from backend.db.models import RevokedToken

    with db.session() as session:
        # Signed-out tokens past their expiry are refused anyway: forget them.
        session.execute(delete(RevokedToken).where(RevokedToken.expires_at < time.time()))
        if session.get(RevokedToken, subject.token_hash) is None:
            session.add(
                RevokedToken(
                    token_hash=subject.token_hash,
                    person_id=person_id,
                    expires_at=subject.expires_at,
                )
            )


def unauthorized(detail: str = "not signed in") -> HTTPException:
    return HTTPException(
        status_code=status.HTTP_401_UNAUTHORIZED,
        detail=detail,
        headers={"WWW-Authenticate": "Bearer"},
    )


def csrf_token_for(settings: Settings, session_token: str) -> str:
    """The CSRF token that goes with one session cookie value."""
    return hmac.new(
        settings.secret.encode(), b"csrf:" + session_token.encode(), hashlib.sha256
    ).hexdigest()


def check_csrf(settings: Settings, request: Request, supplied: str | None) -> None:
    """HTTP 403 unless `supplied` is the CSRF token of the request's session cookie."""
    cookie = request.cookies.get(SESSION_COOKIE)
    if (
        not cookie
        or not supplied
        or not hmac.compare_digest(csrf_token_for(settings, cookie), supplied)
    ):
        raise HTTPException(status.HTTP_403_FORBIDDEN, detail="CSRF token missing or wrong")


def issue_session_cookie(settings: Settings, response: Response, principal: Principal) -> str:
    """Sign `principal` in for the browser: sets SESSION_COOKIE; returns its CSRF token."""
    token = create_access_token(settings, principal.id, principal.username, principal.role)
    response.set_cookie(
        SESSION_COOKIE,
        token,
        max_age=int(settings.access_token_minutes * 60),
        httponly=True,
        samesite="lax",
        secure=settings.cookie_secure,
        path="/",
    )
    return csrf_token_for(settings, token)


def clear_session_cookie(response: Response) -> None:
    response.delete_cookie(SESSION_COOKIE, path="/")


def client_ip(request: Request) -> str:
    return request.client.host if request.client else "unknown"


class LoginThrottle:
    """Failed logins, counted in the database so that every server process shares the count
    (backend.db.throttle): per (username, client IP), and per client IP whatever the names, so
    naming many usernames does not sidestep it. The client IP is the connection's own unless a
    proxy named in the settings (trusted_proxies) forwarded it.

    The methods keep the in-process throttle's signatures (the pages' sign-in uses them too).
    """

    def __init__(
        self,
        db: Database,
        max_failures: int,
        ip_max_failures: int,
        window_s: float,
        lockout_s: float,
    ):
        self.db = db
        self.max_failures = max_failures
        self.ip_max_failures = ip_max_failures
        self.window_s = window_s
        self.lockout_s = lockout_s
        self._failures_seen = 0

    @classmethod
    def from_settings(cls, settings: Settings, db: Database | None = None) -> LoginThrottle:
        if db is None:
            raise ValueError("the login throttle counts in the database: pass the Database")
        return cls(
            db,
            settings.login_max_failures,
            settings.login_ip_max_failures,
            settings.login_window_seconds,
            settings.login_lockout_seconds,
        )

    @staticmethod
    def _keys(username: str, ip: str) -> tuple[str, str]:
        # Digests: any string a client sends (NUL bytes, lone surrogates) is a safe key.
        def digest(text: str) -> str:
            return hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:40]

        name, address = digest(username[:64].lower()), digest(ip[:100])
        return f"name:{name}@{address}", f"ip:{address}"

    def retry_after(self, username: str, ip: str) -> float:
        """Seconds until this name may try again from this IP (0: now)."""
        with self.db.connection(write=False) as connection:
            wait = throttle.locked_for(connection, self._keys(username, ip))
        if wait > 0:
            metrics.login_throttled("locked")
        return wait

    def failed(self, username: str, ip: str) -> None:
        metrics.login_failed()
        pair, by_ip = self._keys(username, ip)
        with self.db.connection() as connection:
            throttle.record_failure(
                connection, pair, self.max_failures, self.window_s, self.lockout_s
            )
            throttle.record_failure(
                connection, by_ip, self.ip_max_failures, self.window_s, self.lockout_s
            )
            self._failures_seen += 1
            if self._failures_seen % 100 == 0:  # keep the table small
                throttle.prune(connection, self.window_s)

    def succeeded(self, username: str, ip: str) -> None:
        # The pair only: one good account must not wash an IP's failures away.
        with self.db.connection() as connection:
            throttle.forget(connection, self._keys(username, ip)[:1])


class LoginBusy(Exception):
    """More sign-ins are waiting to be hashed than the settings allow."""


class HashLimiter:
    """At most `concurrency` password hashes at once in this process, and at most
    `max_waiting` sign-ins waiting for one: the CPU a flood of sign-ins can take is bounded,
    and the waiting ones hold no request thread (they wait on the event loop)."""

    def __init__(self, concurrency: int, max_waiting: int):
        self.limiter = anyio.CapacityLimiter(concurrency)
        self.max_waiting = max_waiting

    @classmethod
    def from_settings(cls, settings: Settings) -> HashLimiter:
        return cls(settings.login_hash_concurrency, settings.login_max_waiting)

    async def run(self, func: Callable[[], T]) -> T:
        """`func()` in a worker thread once a hashing slot is free; LoginBusy if too many wait."""
        stats = self.limiter.statistics()
        if stats.borrowed_tokens >= self.limiter.total_tokens and (
            stats.tasks_waiting >= self.max_waiting
        ):
            metrics.login_throttled("busy")
            raise LoginBusy()
        return await anyio.to_thread.run_sync(func, limiter=self.limiter)


def login_busy() -> HTTPException:
    return HTTPException(
        status.HTTP_503_SERVICE_UNAVAILABLE,
        detail="too many sign-ins at once; retry shortly",
        headers={"Retry-After": "2"},
    )


def refuse_if_locked(request: Request, username: str) -> None:
    """HTTP 429 (with Retry-After) while this name at this IP, or this IP, is locked out."""
    throttle_: LoginThrottle = request.app.state.login_throttle
    wait = throttle_.retry_after(username[:64], client_ip(request))
    if wait > 0:
        seconds = str(math.ceil(wait))
        raise HTTPException(
            status.HTTP_429_TOO_MANY_REQUESTS,
            detail=f"too many failed logins; retry in {seconds} s",
            headers={"Retry-After": seconds},
        )


def check_login(
    request: Request, db: Database, settings: Settings, username: str, password: str
) -> Principal:
    """Verify a username and password, throttled per (username, IP) and per IP: the token
    endpoint's login (the pages' /login uses the same throttle). HTTP 401 on a wrong pair, 429
    while locked out. Blocking: run it through HashLimiter.run from the event loop.
    """
    throttle_: LoginThrottle = request.app.state.login_throttle
    ip = client_ip(request)
    key_name = username[:64]
    refuse_if_locked(request, username)
    person = None
    # Names that cannot exist (NUL bytes, too long) are refused without a database round trip.
    if re.fullmatch(USERNAME_PATTERN, username) and len(password) <= MAX_PASSWORD_LENGTH:
        with db.session(write=False) as session:
            found = authenticate(session, username, password, settings)
            if found is not None:
                person = Principal(found.id, found.username, found.role)
    if person is None:
        throttle_.failed(key_name, ip)
        raise unauthorized("wrong username or password")
    throttle_.succeeded(key_name, ip)
    return person
