"""Fixtures for the browser tests: a live server on a free port and headless Debian Chromium.

The server is the real app (database, control loop, operator socket) on a temporary SQLite file,
served by uvicorn in a background thread, so that the pages talk to it exactly as in `riso serve`.
Chromium is Debian's own binary: nothing is downloaded at test time.
"""

from __future__ import annotations

import re
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn

from server.app import create_app
from server.bench.clients import client_limits
from server.bench.console import CHROMIUM_ARGS as BENCH_CHROMIUM_ARGS
from server.config import Settings
from server.context import build_context
from server.http_protocol import KEEP_ALIVE_S
from tests.conftest import launch_chromium

#: The flags `riso bench --only console` launches the same browser with.
CHROMIUM_ARGS = list(BENCH_CHROMIUM_ARGS)
ADMIN_TOKEN = "web-test-admin-token"
#: Screenshots are kept at the repository root for people (and CI) to look at.
ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts"


@dataclass
class LiveServer:
    """The running server: its base URL, the admin token and an authorised REST client."""

    base_url: str
    admin_token: str
    api: httpx.Client
    #: The server's context, for figures only the server knows (frames the loop received).
    ctx: Any = None

    def new_run(
        self, *, name: str = "console test", condition: str | None = None
    ) -> dict[str, Any]:
        """A fresh study, a participant and its first run (status ``ready``, with its token).

        Args:
            name: the study's name.
            condition: the run's condition; by default the first participant's first one. The
                roster alternates which condition comes first, so a second participant is
                added when the first starts with the other.
        """
        study = self.api.post("/api/studies", json={"name": name, "protocol": "riso-2023"})
        study.raise_for_status()
        for code in ("P01", "P02"):
            part = self.api.post(
                f"/api/studies/{study.json()['id']}/participants", json={"code": code}
            )
            part.raise_for_status()
            if condition is None or part.json()["next_condition"] == condition:
                break
        run = self.api.post(
            f"/api/participants/{part.json()['id']}/runs",
            json={"condition": part.json()["next_condition"]},
        )
        run.raise_for_status()
        return dict(run.json())

    def finish(self, run_id: int) -> None:
        """Finish a running run."""
        self.api.post(f"/api/runs/{run_id}/finish").raise_for_status()


def open_run(page: Any, live_server: LiveServer, study_name: str, run_id: int) -> None:
    """Sign in to the dashboard and open one run of one study from the roster.

    Every test of the session shares one server: the study is picked by its own name, and the
    run's chip by its exact id, so that "#1" cannot match "#12".
    """
    page.goto(f"{live_server.base_url}/dashboard")
    page.get_by_label("Admin token").fill(live_server.admin_token)
    page.get_by_role("button", name="Sign in").click()
    page.locator("#study-list button").filter(has_text=study_name).click()
    page.locator("#study-title").filter(has_text=study_name).wait_for()
    chip = page.locator("#roster button.chip").filter(has_text=re.compile(rf"^#{run_id} "))
    chip.click()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture(scope="session")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data_dir = tmp_path_factory.mktemp("riso-web")
    settings = Settings(
        data_dir=data_dir,
        admin_token=ADMIN_TOKEN,
        database_url=f"sqlite:///{data_dir / 'riso.sqlite3'}",
    )
    ctx = build_context(settings)
    app = create_app(settings, context=ctx)
    port = _free_port()
    config = uvicorn.Config(
        app,
        host="127.0.0.1",
        port=port,
        log_level="warning",
        ws="websockets",
        timeout_keep_alive=KEEP_ALIVE_S,
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn-web-tests", daemon=True)
    thread.start()
    base_url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 20.0
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("the test server did not start within 20 s")
        time.sleep(0.05)
    api = httpx.Client(
        limits=client_limits(),
        base_url=base_url,
        headers={"Authorization": f"Bearer {ADMIN_TOKEN}"},
        timeout=120.0,
    )
    try:
        yield LiveServer(base_url, ADMIN_TOKEN, api, ctx)
    finally:
        api.close()
        server.should_exit = True
        thread.join(timeout=10.0)
        ctx.close()


@pytest.fixture(scope="session")
def browser(playwright_driver: Any) -> Iterator[Any]:
    with launch_chromium(playwright_driver, CHROMIUM_ARGS) as instance:
        yield instance


@pytest.fixture
def page(browser: Any) -> Iterator[Any]:
    """A fresh page at 1280×800, the size the screenshots are judged at."""
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    pg = context.new_page()
    try:
        yield pg
    finally:
        context.close()


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS
