"""The FastAPI application: REST API under /api/v1, OpenAPI docs at /docs, the console pages."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import Depends, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from backend import __version__
from backend.api.access import authorize
from backend.api.errors import (
    ApiError,
    api_error_handler,
    install_domain_error_handlers,
    install_request_error_handlers,
)
from backend.api.routes import (
    audit,
    auth,
    evaluations,
    health,
    jobs,
    live,
    models,
    participants,
    repairs,
    robot,
    robot_view,
    sessions,
    suggestions,
)
from backend.config import Settings, get_settings
from backend.db.session import WalCheckpointer, session_scope
from backend.services.jobs import JobRunner, fail_interrupted_jobs
from backend.services.live import LiveHub
from backend.services.policy import PolicyRegistry
from backend.services.robot import RobotLink, start_bridge_process, stop_bridge_process

FRONTEND_DIR = Path(__file__).resolve().parents[2] / "frontend"
PAGES = ("repair", "console", "sessions", "login")


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app. The schema must already be migrated (``tlfd serve`` runs ``alembic upgrade``)."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        with session_scope(settings) as db:
            fail_interrupted_jobs(db)  # jobs of a process that died are reported failed
        # SQLite: the log is checkpointed off the request path (PostgreSQL: does nothing).
        app.state.wal_checkpointer = WalCheckpointer(settings).start()
        app.state.jobs = JobRunner(settings)
        app.state.policies = PolicyRegistry(settings)
        if settings.warm_policies:
            app.state.policies.warm_active()
        bridge = (
            await asyncio.to_thread(start_bridge_process, settings)
            if settings.start_bridge
            else None
        )
        app.state.robot = RobotLink(settings)
        await app.state.robot.start()  # connects in the background; the app works without a robot
        app.state.live = LiveHub(settings, app.state)
        yield
        await app.state.live.shutdown()  # flushes what the live sessions streamed last
        await app.state.robot.close()
        if bridge is not None:
            stop_bridge_process(bridge)
        app.state.jobs.shutdown()
        app.state.wal_checkpointer.stop()

    app = FastAPI(
        lifespan=lifespan,
        # Every route is checked against backend/api/access.py before its handler runs.
        dependencies=[Depends(authorize)],
        title="Transparent LfD Console",
        version=__version__,
        description="Stores Wizard-of-Oz DTT demonstrations, learns skills/behaviors/actions from them, "
        "and serves transparent KNN suggestions with their neighbor evidence.",
    )
    app.state.settings = settings
    app.add_exception_handler(ApiError, api_error_handler)
    install_request_error_handlers(app)
    app.include_router(health.router, prefix="/api/v1")
    for module in (
        sessions,
        models,
        repairs,
        jobs,
        suggestions,
        evaluations,
        robot,
        auth,
        audit,
        participants,
        live,
        robot_view,
    ):
        app.include_router(module.router)
    app.include_router(auth.users_router)
    install_domain_error_handlers(app)  # after the routers: they add their error types

    app.mount("/static", StaticFiles(directory=FRONTEND_DIR), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(FRONTEND_DIR / "index.html")

    for page in PAGES:
        app.add_api_route(f"/{page}", index, include_in_schema=False, methods=["GET"])
    return app
