"""The FastAPI application: one router per resource under /api, the operator socket, the pages."""

from __future__ import annotations

import json
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from server.api.routes import (
    control,
    health,
    operator_ws,
    participants,
    results,
    runs,
    studies,
    trials,
)
from server.config import Settings, get_settings
from server.context import ServerContext, build_context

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
    )
    if context is not None:
        app.state.ctx = context
    for module in (health, studies, participants, runs, trials, results, control):
        app.include_router(module.router, prefix="/api")
    app.include_router(operator_ws.router)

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
            # The 3D view runs on its own port; tell the page where (viser has no auth of its
            # own, so it stays on loopback and the URL is no secret).
            html = (WEB_DIR / "console.html").read_text(encoding="utf-8")
            viewer = getattr(request.app.state.ctx, "viewer", None)
            url = getattr(viewer, "url", None)
            if isinstance(url, str):
                script = f"<script>window.RISO_VIEWER_URL = {json.dumps(url)};</script>"
                html = html.replace("</head>", f"{script}\n</head>", 1)
            return HTMLResponse(html, headers={"Cache-Control": "no-store"})

        @app.get("/dashboard", include_in_schema=False)
        def dashboard() -> FileResponse:
            return FileResponse(WEB_DIR / "dashboard.html")

    @app.get("/", include_in_schema=False)
    def root() -> RedirectResponse:
        return RedirectResponse("/dashboard")

    return app
