"""Fixtures for the 3D view's tests: free ports, the repository root, and a server with its view."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from server.bench.clients import client_limits

REPO_ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@dataclass
class ViewServer:
    """A running server with the 3D view's process, and one ready run."""

    ctx: Any
    base_url: str
    #: An admin-authorised client of the server.
    api: httpx.Client
    app: Any
    #: The ready run (``POST /api/participants/{id}/runs``'s answer, with its operator token).
    run: dict[str, Any]


@contextmanager
def server_with_view(data_dir: Path, admin_token: str, study_name: str) -> Iterator[ViewServer]:
    """The real server (uvicorn, SQLite in ``data_dir``) with the viewer's process and the view's
    own origin, as ``riso serve`` runs them, and a study with one participant's first run."""
    from server.app import create_app
    from server.bench.loop import serve_in_thread
    from server.config import Settings
    from server.context import build_context
    from server.viewer.process import start_viewer, stop_viewer

    settings = Settings(data_dir=data_dir, admin_token=admin_token, viser_port=free_port())
    ctx = build_context(settings)
    try:
        start_viewer(ctx, settings)
        app = create_app(settings, context=ctx)
        headers = {"Authorization": f"Bearer {admin_token}"}
        with (
            serve_in_thread(app, view_origin=True) as base_url,
            httpx.Client(
                limits=client_limits(), base_url=base_url, headers=headers, timeout=60.0
            ) as api,
        ):
            study = api.post("/api/studies", json={"name": study_name, "protocol": "riso-2023"})
            study_id = study.raise_for_status().json()["id"]
            part = api.post(f"/api/studies/{study_id}/participants", json={"code": "P01"})
            participant = part.raise_for_status().json()
            run = api.post(
                f"/api/participants/{participant['id']}/runs",
                json={"condition": participant["condition_order"][0]},
            )
            yield ViewServer(ctx, base_url, api, app, dict(run.raise_for_status().json()))
    finally:
        stop_viewer(ctx)
        ctx.close()
