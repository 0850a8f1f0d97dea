"""Sign-in (OAuth2 password flow), the caller's identity, and accounts (admin)."""

from __future__ import annotations

import functools
from typing import Annotated

from fastapi import APIRouter, Depends, Path, Response, status
from fastapi.security import OAuth2PasswordRequestForm
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request

from backend.api.deps import AdminUser, CurrentUser, DatabaseDep, SettingsDep
from backend.api.errors import responses
from backend.api.schemas import AccountOut, TokenOut, UserCreate, UserOut, UserPatch
from backend.api.security import (
    HashLimiter,
    LoginBusy,
    TokenSubject,
    check_login,
    clear_session_cookie,
    create_access_token,
    login_busy,
    refuse_if_locked,
    revoke_token,
)
from backend.db.models import ROLE_TIER, Person
from backend.db.people import (
    create_person,
    list_people,
    require_person,
    set_disabled,
    set_password,
)

router = APIRouter(tags=["auth"])


@router.post(
    "/auth/token",
    response_model=TokenOut,
    summary="Sign in: username and password (form fields) for a bearer token",
    responses=responses(400, 401, 413, 422, 429, 503),
)
async def issue_token(
    request: Request,
    form: Annotated[OAuth2PasswordRequestForm, Depends()],
    db: DatabaseDep,
    settings: SettingsDep,
) -> TokenOut:
    # async: a sign-in waits for a hashing slot on the event loop, not in a request thread, so
    # a flood of sign-ins leaves the other endpoints their threads.
    limiter: HashLimiter = request.app.state.hash_limiter
    # A locked-out name or IP is refused before it waits for a hashing slot.
    await run_in_threadpool(refuse_if_locked, request, form.username)
    try:
        person = await limiter.run(
            functools.partial(check_login, request, db, settings, form.username, form.password)
        )
    except LoginBusy:
        raise login_busy() from None
    token = create_access_token(settings, person.id, person.username, person.role)
    return TokenOut(access_token=token, expires_in=int(settings.access_token_minutes * 60))


@router.get(
    "/me",
    response_model=UserOut,
    summary="Who the token belongs to",
    responses=responses(401, 503),
)
def me(user: CurrentUser) -> UserOut:
    return UserOut(username=user.username, role=user.role, tier=user.tier)


@router.post(
    "/auth/logout",
    status_code=204,
    response_class=Response,
    summary="Sign out: the token (or page session) of this call stops working at once",
    responses=responses(401, 403, 503),
)
def logout(request: Request, user: CurrentUser, db: DatabaseDep) -> Response:
    subject: TokenSubject = request.state.token_subject
    revoke_token(db, subject, user.id)
    response = Response(status_code=status.HTTP_204_NO_CONTENT)
    if user.via_cookie:
        clear_session_cookie(response)
    return response


def account_out(person: Person) -> AccountOut:
    return AccountOut(
        username=person.username,
        role=person.role,
        tier=ROLE_TIER.get(person.role),
        disabled=person.disabled,
    )


@router.post(
    "/users",
    status_code=201,
    response_model=UserOut,
    summary="Create an account (admin)",
    responses=responses(401, 403, 409, 413, 422, 503),
)
def create_user(
    body: UserCreate, user: AdminUser, db: DatabaseDep, settings: SettingsDep
) -> UserOut:
    with db.session() as session:
        person = create_person(session, body.username, body.password, body.role, settings)
        return UserOut(username=person.username, role=person.role, tier=ROLE_TIER.get(person.role))


@router.get(
    "/users",
    response_model=list[AccountOut],
    summary="Every account (admin)",
    responses=responses(401, 403, 503),
)
def users(user: AdminUser, db: DatabaseDep) -> list[AccountOut]:
    with db.session(write=False) as session:
        return [account_out(p) for p in list_people(session)]


@router.patch(
    "/users/{username}",
    response_model=AccountOut,
    summary="Disable or enable an account, or set its password (admin); acts at once",
    responses=responses(401, 403, 404, 409, 413, 422, 503),
)
def patch_user(
    username: Annotated[str, Path(max_length=64, description="the name, in any case")],
    body: UserPatch,
    user: AdminUser,
    db: DatabaseDep,
    settings: SettingsDep,
) -> AccountOut:
    with db.session() as session:
        person = require_person(session, username)
        if body.password is not None:
            set_password(session, person, body.password, settings)
        if body.disabled is not None:
            set_disabled(session, person, body.disabled)
        return account_out(person)
