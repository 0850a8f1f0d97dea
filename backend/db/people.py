"""Accounts: people with a role and an argon2id password hash.

Usernames are unique without regard to case (a unique index on lower(username)), and any case
of a name finds its account. A disabled account cannot sign in, and its tokens are refused.
"""

from __future__ import annotations

import re
import threading
import time

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.db.errors import Conflict, NotFound
from backend.db.models import Person, Role
from backend.settings import Settings, get_settings

USERNAME_PATTERN = r"^[A-Za-z0-9_.@-]{1,64}$"
MIN_PASSWORD_LENGTH = 8
MAX_PASSWORD_LENGTH = 256

_hashers: dict[tuple[int, int, int], PasswordHasher] = {}


def _hasher(settings: Settings | None) -> PasswordHasher:
    s = settings or get_settings()
    params = (s.argon2_time_cost, s.argon2_memory_kib, s.argon2_parallelism)
    if params not in _hashers:
        _hashers[params] = PasswordHasher(
            time_cost=params[0], memory_cost=params[1], parallelism=params[2]
        )
    return _hashers[params]


def hash_password(password: str, settings: Settings | None = None) -> str:
    return _hasher(settings).hash(password)


def verify_password(password_hash: str, password: str) -> bool:
    """True if `password` matches; the hash carries its own parameters."""
    try:
        return PasswordHasher().verify(password_hash, password)
    except (VerificationError, InvalidHashError):
        return False


def check_new_account(username: str, password: str, role: str) -> None:
    if not re.fullmatch(USERNAME_PATTERN, username):
        raise ValueError("username must be 1-64 characters of letters, digits, _ . @ -")
    if not MIN_PASSWORD_LENGTH <= len(password) <= MAX_PASSWORD_LENGTH:
        raise ValueError(
            f"password must be {MIN_PASSWORD_LENGTH}-{MAX_PASSWORD_LENGTH} characters long"
        )
    if role not in tuple(Role):
        raise ValueError(f"unknown role {role!r}; expected one of {', '.join(Role)}")


def create_person(
    session: Session, username: str, password: str, role: str, settings: Settings | None = None
) -> Person:
    """A new account; ValueError for a bad name, password or role, Conflict if the name is taken."""
    check_new_account(username, password, role)
    if get_person_by_username(session, username) is not None:
        raise Conflict(f"username {username!r} is taken")
    person = Person(username=username, role=role, password_hash=hash_password(password, settings))
    try:
        with session.begin_nested():
            session.add(person)
    except IntegrityError as exc:  # a concurrent create of the same name
        raise Conflict(f"username {username!r} is taken") from exc
    return person


def get_person_by_username(session: Session, username: str) -> Person | None:
    """The account named `username`, in any case."""
    return session.scalars(
        select(Person).where(func.lower(Person.username) == username.lower())
    ).first()


def require_person(session: Session, username: str) -> Person:
    """The account named `username` (any case); NotFound otherwise."""
    person = get_person_by_username(session, username)
    if person is None:
        raise NotFound(f"no account {username[:64]!r}")
    return person


def revoke_tokens(person: Person) -> None:
    """Refuse every token issued to `person` until now (every process: read per request)."""
    person.tokens_valid_after = time.time()


def set_password(
    session: Session, person: Person, password: str, settings: Settings | None = None
) -> Person:
    """A new password; the person's existing tokens stop working. ValueError for a bad one."""
    if not MIN_PASSWORD_LENGTH <= len(password) <= MAX_PASSWORD_LENGTH:
        raise ValueError(
            f"password must be {MIN_PASSWORD_LENGTH}-{MAX_PASSWORD_LENGTH} characters long"
        )
    person.password_hash = hash_password(password, settings)
    revoke_tokens(person)
    session.flush()
    return person


def set_disabled(session: Session, person: Person, disabled: bool) -> Person:
    """Disable (tokens refused, no sign-in) or enable an account. Tokens from before a disable
    stay refused after enabling again. Conflict for disabling the last enabled admin."""
    if disabled and not person.disabled and person.role == Role.admin:
        others = session.scalar(
            select(func.count())
            .select_from(Person)
            .where(Person.role == Role.admin, Person.disabled.is_(False), Person.id != person.id)
        )
        if not others:
            raise Conflict(f"{person.username!r} is the last enabled admin")
    if disabled:
        revoke_tokens(person)
    person.disabled = disabled
    session.flush()
    return person


def list_people(session: Session) -> list[Person]:
    return list(session.scalars(select(Person).order_by(Person.id)))


_dummy_hashes: dict[int, str] = {}
# Seconds a sign-in waits for a hashing slot before it is answered "busy".
HASH_WAIT_S = 10.0
_slots: dict[int, threading.BoundedSemaphore] = {}
_slots_lock = threading.Lock()


class HashBusy(Exception):
    """No password-hashing slot came free in time (a flood of sign-ins): retry later."""


def _hash_slots(settings: Settings | None) -> threading.BoundedSemaphore:
    """The process's bound on concurrent password checks (settings.login_hash_concurrency)."""
    n = (settings or get_settings()).login_hash_concurrency
    with _slots_lock:
        if n not in _slots:
            _slots[n] = threading.BoundedSemaphore(n)
        return _slots[n]


def authenticate(
    session: Session, username: str, password: str, settings: Settings | None = None
) -> Person | None:
    """The person if the password is right and the account enabled, else None.

    At most settings.login_hash_concurrency checks run at once in a process, whatever the entry
    (the token endpoint, the pages' sign-in): HashBusy if no slot comes free in HASH_WAIT_S.
    """
    # A name that cannot exist (NUL bytes, too long) never reaches the database.
    valid = re.fullmatch(USERNAME_PATTERN, username) is not None
    person = get_person_by_username(session, username) if valid else None
    slots = _hash_slots(settings)
    if not slots.acquire(timeout=HASH_WAIT_S):
        raise HashBusy("too many sign-ins at once; retry shortly")
    try:
        if person is None or person.disabled:
            # Verify against a dummy hash of the same cost, so an unknown name takes as long as
            # a wrong password and does not reveal which names exist.
            hasher = _hasher(settings)
            dummy = _dummy_hashes.setdefault(id(hasher), hasher.hash("not a password"))
            verify_password(dummy, password)
            return None
        return person if verify_password(person.password_hash, password) else None
    finally:
        slots.release()
