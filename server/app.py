"""The FastAPI application: one router per resource under /api, the operator socket, the pages."""

from __future__ import annotations

import json
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import sqlalchemy as sa
import swagger_ui
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from server.api.guard import RequestGuard, Scope
from server.api.routes import (
    console_link,
    control,
    health,
    operator_ws,
    participants,
    results,
    runs,
    scene,
    studies,
    trials,
)
from server.config import Settings, get_settings
from server.context import ServerContext, build_context
from server.db import crud
from server.viewer import proxy as viewer_proxy

log = logging.getLogger(__name__)
WEB_DIR = Path(__file__).resolve().parent.parent / "web"


def create_app(
    settings: Settings | None = None, *, context: ServerContext | None = None
) -> FastAPI:
    """Build the app. With ``context`` the caller owns the server's parts (tests do this)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        owned = context is None
        ctx = context or build_context(settings or get_settings())
        app.state.ctx = ctx
        try:
            yield
        finally:
            if owned:
                ctx.close()

    app = FastAPI(
        title="RISO console",
        summary="Shared control of a Franka arm with a RISO gripper, and its user studies",
        version="0.1.0",
        lifespan=lifespan,
        # The docs page is served below from local assets (the default loads them from a CDN,
        # and the lab network may have no internet); ReDoc has no offline bundle here.
        docs_url=None,
        redoc_url=None,
    )
    _mount_offline_docs(app)
    if context is not None:
        app.state.ctx = context

    def admin_token(scope: Scope) -> str | None:
        ctx = getattr(scope["app"].state, "ctx", None)
        return None if ctx is None else str(ctx.admin.token)

    limits = context.settings if context is not None else (settings or get_settings())
    app.add_middleware(
        RequestGuard,
        max_body_bytes=limits.max_body_bytes,
        admin_token=admin_token,
    )
    for module in (
        health,
        studies,
        participants,
        runs,
        console_link,
        trials,
        results,
        control,
        scene,
    ):
        app.include_router(module.router, prefix="/api")
    app.include_router(operator_ws.router)
    app.include_router(console_link.page_router)
    # The 3D view behind the server's tokens, on its port (server.viewer.proxy).
    app.include_router(viewer_proxy.router)

    # The data layer's domain errors (server.db.crud), raised from any route or what it calls:
    # one handler each instead of a try/except in every route.
    @app.exception_handler(crud.NotFound)
    async def not_found(_: Request, exc: crud.NotFound) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=404)

    @app.exception_handler(crud.Conflict)
    async def conflict(_: Request, exc: crud.Conflict) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(sa.exc.OperationalError)
    async def storage_unavailable(_: Request, exc: sa.exc.OperationalError) -> JSONResponse:
        # The database is away or cannot write (a full disk, a lost connection): the request may
        # be repeated once it is back (finishing a run, for one, is), so say that, not "500".
        cause = str(exc.orig).splitlines()[0] if exc.orig is not None else type(exc).__name__
        log.error("request failed on the database: %s", cause)
        return JSONResponse(
            {"detail": f"the database cannot take this now ({cause}); try again once it is back"},
            status_code=503,
        )

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        # 422 with the field names, and never the offending body echoed back in full.
        detail = [
            {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
            for e in exc.errors()
        ]
        return JSONResponse({"detail": detail}, status_code=422)

    if WEB_DIR.is_dir():
        app.mount("/web", StaticFiles(directory=WEB_DIR), name="web")

        @app.get("/console", include_in_schema=False)
        def console(request: Request) -> HTMLResponse:
            # The 3D view is served under /viewer/ on this port, behind the operator's token:
            # tell the page it is there (the page opens its own session with its token).
            html = (WEB_DIR / "console.html").read_text(encoding="utf-8")
            viewer = getattr(request.app.state.ctx, "viewer", None)
            if getattr(viewer, "alive", False):
                script = f"<script>window.RISO_VIEWER_PATH = {json.dumps('/viewer/')};</script>"
                html = html.replace("</head>", f"{script}\n</head>", 1)
            # Origin-Agent-Cluster: the console's origin is keyed by origin, not by site, so
            # the 3D view framed from the view's own origin (another port of this host:
            # server/viewer/origin.py) renders in another renderer process. Ports alone do not
            # make another site: without the header the framed view shared this process and,
            # rendered in software, cut the console's input timers to about 1 run/s.
            headers = {"Cache-Control": "no-store", "Origin-Agent-Cluster": "?1"}
            return HTMLResponse(html, headers=headers)

        @app.get("/dashboard", include_in_schema=False)
        def dashboard() -> FileResponse:
            # Origin-keyed for the same reason as the console: the 3D view it frames from the
            # view's origin then renders in another process (its polling and e-stop stay live).
            return FileResponse(WEB_DIR / "dashboard.html",
                                headers={"Origin-Agent-Cluster": "?1"})  # fmt: skip

    @app.get("/", include_in_schema=False)
    def root() -> RedirectResponse:
        return RedirectResponse("/dashboard")

    return app


def _mount_offline_docs(app: FastAPI) -> None:
    """``/docs`` with Swagger UI's files from the ``swagger-ui-py`` package, not a CDN
    (FastAPI's "self-hosting JavaScript and CSS for docs" recipe). Only its static files are
    used: its Swagger UI 5 reads the OpenAPI 3.1 that FastAPI writes (4.x cannot)."""
    assets = Path(swagger_ui.__file__).parent / "static"
    app.mount("/docs-assets", StaticFiles(directory=assets), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} API",
            swagger_js_url="/docs-assets/swagger-ui-bundle.js",
            swagger_css_url="/docs-assets/swagger-ui.css",
            swagger_favicon_url="/docs-assets/favicon-32x32.png",
        )
