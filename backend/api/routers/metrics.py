"""GET /metrics for Prometheus, and the HTTP request metrics (backend/metrics.py has the rest).

Who may read it: without LADDER_METRICS_TOKEN, clients on the loopback interface only (the
connection's address, after LADDER_TRUSTED_PROXIES); with it, anyone who sends
`Authorization: Bearer <token>`, and no one without it.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import re
import time

from fastapi import FastAPI, HTTPException, Request, Response, status
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend import metrics
from backend.api.errors import responses
from backend.settings import Settings


def _loopback(host: str | None) -> bool:
    try:
        return host is not None and ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_metrics_access(settings: Settings, request: Request) -> None:
    """401/403 unless the caller may read /metrics (see the module's docstring)."""
    token = settings.metrics_token
    if token:
        scheme, _, supplied = request.headers.get("authorization", "").partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(
            supplied.strip().encode(), token.encode()
        ):
            raise HTTPException(
                status.HTTP_401_UNAUTHORIZED,
                detail="/metrics needs Authorization: Bearer <LADDER_METRICS_TOKEN>",
                headers={"WWW-Authenticate": "Bearer"},
            )
        return
    if not _loopback(request.client.host if request.client else None):
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            detail="/metrics answers local clients only; set LADDER_METRICS_TOKEN to scrape it "
            "from elsewhere",
        )


log = logging.getLogger("ladder.metrics")

_PARAM = re.compile(r"{(\w+)(?::\w+)?}")


_TEMPLATES: dict[int, str] = {}  # id(route) -> its full template (routes live with the app)


def route_template(scope: Scope) -> str:
    """The matched route's template with its prefix ("/api/v1/frames/{frame_id}.png"): the
    request's path with each path parameter's value put back as {name}, right to left (an
    included router's route knows only its own part of the template)."""
    route = scope.get("route")
    local = getattr(route, "path", None)
    if local is None:  # a mount (static files: its prefix), or nothing matched (404)
        return f"{scope['root_path']}/*" if scope.get("root_path") else "unmatched"
    known = _TEMPLATES.get(id(route))
    if known is not None:
        return known
    path, params, end = scope["path"], scope.get("path_params", {}), len(scope["path"])
    for name in reversed(_PARAM.findall(local)):
        value = str(params.get(name, ""))
        start = path.rfind(value, 0, end) if value else -1
        if start < 0:
            return local
        path = f"{path[:start]}{{{name}}}{path[start + len(value) :]}"
        end = start
    _TEMPLATES[id(route)] = path
    return path


class HttpMetrics:
    """Counts every HTTP response by method, route template (not the raw path, whose ids would
    make a series per frame) and status, and times it. Pure ASGI: a streamed export is timed to
    its last byte without buffering it."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        code = 500  # an exception before the response started is answered 500

        async def send_wrapper(message: Message) -> None:
            nonlocal code
            if message["type"] == "http.response.start":
                code = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            elapsed = time.perf_counter() - started
            try:
                metrics.http_request(scope["method"], route_template(scope), code, elapsed)
            except Exception:  # counting must never cost a request its answer
                log.exception("metrics: counting %s %s failed", scope["method"], scope["path"])


def register(app: FastAPI) -> None:
    app.add_middleware(HttpMetrics)
    db = app.state.db
    settings: Settings = app.state.settings

    @app.get(
        "/metrics",
        tags=["meta"],
        summary="Prometheus metrics of the server and every worker (text exposition format)",
        response_class=Response,
        responses={
            200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "the metrics"},
            **responses(401, 403),
        },
    )
    def get_metrics(request: Request) -> Response:
        # Sync: the scrape reads the shared files and counts in the database in a request
        # thread, off the event loop.
        check_metrics_access(settings, request)
        registry = metrics.registry_for_scrape(metrics.DatabaseCollector(db))
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
