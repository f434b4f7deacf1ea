"""``riso serve``: the whole system in one process."""

from __future__ import annotations

import gc
import ipaddress
import logging
import sys
from pathlib import Path

import uvicorn

from server.app import create_app
from server.config import Settings
from server.context import build_context

log = logging.getLogger(__name__)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def serve(
    *,
    host: str | None = None,
    port: int | None = None,
    viser_port: int | None = None,
    backend: str | None = None,
    rig: Path | None = None,
    allow_lan: bool = False,
) -> int:
    overrides: dict[str, object] = {}
    for key, value in (("host", host), ("port", port), ("viser_port", viser_port),
                       ("backend", backend), ("rig", rig)):  # fmt: skip
        if value is not None:
            overrides[key] = value
    settings = Settings(**overrides)  # type: ignore[arg-type]
    if not _is_loopback(settings.host) and not allow_lan:
        print(
            f"riso: refusing to listen on {settings.host}: pass --allow-lan to serve the lab "
            "network (the API is token-protected, the 3D view is not)",
            file=sys.stderr,
        )
        return 2
    if settings.backend == "hardware" and settings.rig is None:
        print("riso: --backend hardware needs --rig rig.toml", file=sys.stderr)
        return 2
    # A short GIL switch interval lets the control loop thread preempt request handling quickly.
    sys.setswitchinterval(0.001)
    ctx = build_context(settings)
    viewer_url = _start_viewer(ctx, settings)
    base = f"http://{settings.host}:{settings.port}"
    print(f"RISO console running ({settings.backend} backend, {_db_name(settings)})", flush=True)
    print(f"  dashboard: {base}/dashboard", flush=True)
    print(f"  console:   {base}/console?token=<operator token of a run>", flush=True)
    print(f"  3D view:   {viewer_url}", flush=True)
    print(f"  API docs:  {base}/docs", flush=True)
    print(f"  {ctx.admin.describe_source()}", flush=True)
    app = create_app(settings, context=ctx)
    # Everything built at start-up lives for the whole session: move it out of the collector's
    # reach, so that no full collection pauses the control loop in the middle of a run.
    gc.collect()
    gc.freeze()
    try:
        # A frame larger than this is refused by the protocol layer before it is read whole
        # (the operator socket's own limit is 4 KiB; uvicorn's default would be 16 MiB).
        uvicorn.run(
            app,
            host=settings.host,
            port=settings.port,
            log_level="warning",
            ws_max_size=65_536,
        )
    finally:
        ctx.close()
    return 0


def _db_name(settings: Settings) -> str:
    url = settings.resolved_database_url()
    return "SQLite " + url.removeprefix("sqlite:///") if url.startswith("sqlite") else "PostgreSQL"


def _start_viewer(ctx: object, settings: Settings) -> str:
    try:
        from server.viewer import start_viewer
    except ImportError:
        return "(3D view not available)"
    return start_viewer(ctx, settings)
