"""Every error as JSON {"detail": ...} with the right status; no malformed request gets a 500.

Domain errors map to statuses here (NotFound 404, Conflict 409, ValueError 422), so routes just
call services. Validation errors are re-rendered without the offending input (which may be NaN,
not JSON-encodable). BodySizeLimit answers 413 before a large body is read.
"""

from __future__ import annotations

import json
import logging
import time
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend.db.errors import Conflict, InvalidInput, NotFound
from backend.db.people import HashBusy
from backend.storage import is_storage_full

log = logging.getLogger("ladder.api")

STORAGE_FULL = "storage full: the server cannot store anything until space is freed"
# After a write failed for want of space, /health reports storage full for this long (a full
# PostgreSQL disk, or SQLite's size limit, is not visible in the data folder's free space).
STORAGE_FULL_MEMORY_S = 60.0


def storage_full_response(request: Request, exc: BaseException) -> JSONResponse:
    """507 "storage full", remembered for /health."""
    log.error("storage full on %s %s: %s", request.method, request.url.path, exc)
    request.app.state.storage_full_until = time.monotonic() + STORAGE_FULL_MEMORY_S
    return _error(507, STORAGE_FULL)


def _error(status_code: int, detail: Any, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(
        {"detail": jsonable_encoder(detail)}, status_code=status_code, headers=headers
    )


def _clean_validation_errors(errors: Any) -> list[dict[str, Any]]:
    out = []
    for e in errors:
        msg = str(e.get("msg", "invalid"))
        out.append(
            {
                "loc": [str(x) if not isinstance(x, int) else x for x in e.get("loc", ())],
                "msg": msg,
                "type": str(e.get("type", "value_error")),
            }
        )
    return out


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return _error(exc.status_code, exc.detail, getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        return _error(422, _clean_validation_errors(exc.errors()))

    @app.exception_handler(NotFound)
    async def _not_found(request: Request, exc: NotFound) -> JSONResponse:
        return _error(404, str(exc))

    @app.exception_handler(Conflict)
    async def _conflict(request: Request, exc: Conflict) -> JSONResponse:
        return _error(409, str(exc))

    @app.exception_handler(InvalidInput)
    async def _invalid(request: Request, exc: InvalidInput) -> JSONResponse:
        detail = [
            {"loc": ["body", *e["loc"]], "msg": e["msg"], "type": "value_error"} for e in exc.errors
        ]
        return _error(422, detail)

    @app.exception_handler(HashBusy)
    async def _hash_busy(request: Request, exc: HashBusy) -> JSONResponse:
        return _error(503, str(exc), {"Retry-After": "2"})

    @app.exception_handler(ValueError)
    async def _value(request: Request, exc: ValueError) -> JSONResponse:
        return _error(422, str(exc))

    @app.exception_handler(OperationalError)
    async def _busy(request: Request, exc: OperationalError) -> JSONResponse:
        # SQLite "database is locked" after the busy timeout, a dropped PostgreSQL connection:
        # transient, so tell the client to retry rather than report a server bug. A full disk
        # is not transient, and says so.
        if is_storage_full(exc):
            return storage_full_response(request, exc)
        log.warning("database unavailable: %s", exc)
        return _error(503, "database busy; retry shortly", {"Retry-After": "1"})

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        if is_storage_full(exc):  # ENOSPC from a file write (frames, policies)
            return storage_full_response(request, exc)
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _error(500, "internal server error")


class _BodyTooLarge(StarletteHTTPException):
    """Raised from receive(): an HTTPException, so FastAPI's body parsing passes it through."""

    def __init__(self, max_bytes: int):
        super().__init__(413, f"request body larger than {max_bytes} bytes")


class BodySizeLimit:
    """Refuse request bodies over `max_bytes` with 413 (by Content-Length, or while streaming)."""

    def __init__(self, app: ASGIApp, max_bytes: int):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    await _send_json(send, 400, "Content-Length is not a number")
                    return
                if length > self.max_bytes:
                    await _send_json(send, 413, _BodyTooLarge(self.max_bytes).detail)
                    return
        received = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise _BodyTooLarge(self.max_bytes)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _BodyTooLarge as exc:
            if not started:
                await _send_json(send, 413, exc.detail)


async def _send_json(send: Send, status_code: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status_code,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses=` for the error statuses a route may answer."""
    from backend.api.schemas import ErrorOut

    described = {
        400: "malformed request",
        401: "not signed in, or the token is invalid or expired",
        403: "the caller's role may not do this (or a cookie request without its CSRF token)",
        404: "unknown id",
        409: "conflict with the current state",
        413: "request body too large",
        422: "invalid input; detail names the offending field or component",
        429: "too many failed logins; retry after Retry-After seconds",
        503: "database busy; retry",
        507: "storage full: nothing was stored",
    }
    return {c: {"model": ErrorOut, "description": described[c]} for c in codes}
