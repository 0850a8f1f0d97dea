"""The app factory: `create_app(settings=None) -> FastAPI`.

Refuses to build on an out-of-date schema (SchemaOutOfDate names `ladder migrate`). Every route
is added here, by name: the /api/v1 routers of backend/api/routers/, /docs and /metrics, the
browser pages of backend/api/pages/, the /api/v1 routers the pages use, and /static. A new router
is added to this file.
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import anyio.to_thread
from fastapi import FastAPI
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from backend.api.errors import BodySizeLimit, install_error_handlers
from backend.api.pages import console, site
from backend.api.pages.rendering import FRONTEND_DIR
from backend.api.routers import (
    auth,
    dashboard,
    docs,
    exports,
    history,
    labelling,
    lease,
    marketplace,
    metrics,
    run_control,
    runs,
    tutorial,
    world,
    world_snapshots,
)
from backend.api.routers.dashboard import SvgCache
from backend.api.routers.labelling import API_PREFIX, FrameKeyCache
from backend.api.security import HashLimiter, LoginThrottle
from backend.api.virtual_robot import VirtualRobots
from backend.db.frames import FrameStore
from backend.db.migrate import check_schema_current
from backend.db.policies import policy_store
from backend.db.session import Database
from backend.settings import Settings, get_settings
from backend.storage import check_data_dir_writable, free_bytes

# The /api/v1 routers (API.md), in the order they are matched.
API_ROUTERS = (auth, runs, labelling, exports)
MORE_API_ROUTERS = (run_control, world_snapshots)  # after /docs and /metrics, as they always were
PAGES = (site, console)  # the browser pages (not in the OpenAPI document)
# /api/v1 beyond API.md, for the pages
PAGE_API_ROUTERS = (world, tutorial, lease, dashboard, history, marketplace)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    # One line naming the folder, not the driver's traceback from deep inside the first write.
    check_data_dir_writable(settings)
    db = Database(
        settings.sqlalchemy_url,
        sqlite_busy_timeout_ms=settings.sqlite_busy_timeout_ms,
        background_checkpoints=True,  # no request pays for a WAL checkpoint
        # A connection kept for every request thread: connections opened beyond pool_size are
        # closed again on return, and PostgreSQL then starts a new backend process for the
        # next one (11% of the server's CPU under labelling load).
        pool_size=settings.server_threads,
        max_overflow=8,
    )
    try:
        check_schema_current(db.engine)
    except Exception:
        db.dispose()
        raise

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Sync routes and database work run in anyio's thread pool. With one process and the
        # GIL, more threads than this only add contention (measured: benchmarks/api.py).
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.server_threads
        yield
        db.dispose()

    app = FastAPI(
        title="Ladder",
        version="1",
        summary="Hierarchical DAgger with a hierarchy of supervisors ranked by cost",
        description="The REST API of API.md. Controls are [d_rotation_rad, d_extension_m, "
        'd_gripper_m, d_turntable_rad]. Every error is JSON {"detail": ...}.',
        lifespan=lifespan,
        docs_url=None,  # served from local files by routers/docs.py
        redoc_url=None,
        # Ladder exports no OpenTelemetry data; FastAPI's own instrumentation cost ~8% of the
        # labelling routes' CPU even with nothing listening.
        telemetry={"tracing": False, "metrics": False, "logs": False, "operation_spans": False},
    )
    app.state.settings = settings
    app.state.db = db
    app.state.frame_store = FrameStore(settings.frames_dir)
    app.state.policy_store = policy_store(settings.policies_dir)
    app.state.login_throttle = LoginThrottle.from_settings(settings, db)
    app.state.hash_limiter = HashLimiter.from_settings(settings)
    app.state.frame_keys = FrameKeyCache()
    app.state.svg_cache = SvgCache()
    app.state.virtual_robots = VirtualRobots()
    app.state.storage_full_until = 0.0  # set by errors.storage_full_response

    install_error_handlers(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)

    @app.get(
        f"{API_PREFIX}/health",
        tags=["meta"],
        summary='Liveness: no database, no auth; 503 with status "storage full" when it is',
        response_model=dict[str, str],
        responses={503: {"description": '{"status": "storage full", "detail": "..."}'}},
    )
    async def health() -> dict[str, str] | JSONResponse:
        free = free_bytes(settings.data_dir)
        low = free is not None and free < settings.storage_min_free_bytes
        if low or app.state.storage_full_until > time.monotonic():
            where = f"{free} bytes free in {settings.data_dir}" if low else "a write failed"
            return JSONResponse(
                {"status": "storage full", "detail": f"storage full: {where}"}, status_code=503
            )
        return {"status": "ok"}

    for module in API_ROUTERS:
        app.include_router(module.router, prefix=API_PREFIX)
    docs.register(app)  # /docs: Swagger UI from local files
    metrics.register(app)  # /metrics, and the middleware that counts requests
    for module in MORE_API_ROUTERS:
        app.include_router(module.router, prefix=API_PREFIX)
    for module in PAGES:
        app.include_router(module.router)
    for module in PAGE_API_ROUTERS:
        app.include_router(module.router, prefix=API_PREFIX)
    app.mount("/static", StaticFiles(directory=str(FRONTEND_DIR / "static")), name="static")
    return app
