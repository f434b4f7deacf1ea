"""Fixtures for the 3D view's tests: free ports and a live server context on a temp database."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from server.config import Settings
from server.context import ServerContext, build_context

REPO_ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@pytest.fixture
def live_context(tmp_path: Path) -> Iterator[tuple[ServerContext, Settings]]:
    """A ServerContext with its control loop running (sim backend) on a temp SQLite file."""
    settings = Settings(data_dir=tmp_path, viser_port=free_port(), admin_token="test-token")
    ctx = build_context(settings)
    try:
        yield ctx, settings
    finally:
        from server.viewer import stop_viewer

        stop_viewer(ctx)
        ctx.close()
