"""Console links in headless Chromium: no link, a finished run's link, a re-issued link."""

from __future__ import annotations

import time
from typing import Any

import pytest

from tests.web.conftest import LiveServer

pytestmark = pytest.mark.browser


def _sockets_opened(page: Any) -> list[str]:
    opened: list[str] = []
    page.on("websocket", lambda ws: opened.append(ws.url))
    return opened


def test_a_page_without_a_token_says_it_needs_the_link_and_never_connects(
    page: Any, live_server: LiveServer
) -> None:
    opened = _sockets_opened(page)
    page.goto(f"{live_server.base_url}/console")
    banner = page.locator("#banner")
    banner.wait_for(state="visible")
    time.sleep(1.0)
    text = banner.text_content() or ""
    assert "link" in text and "Reconnecting" not in text, text
    assert page.locator("#conn").text_content() == "no operator token"
    assert opened == []


def test_a_finished_runs_link_says_so_and_stops_retrying(
    page: Any, live_server: LiveServer
) -> None:
    run = live_server.new_run(name="finished link")
    live_server.api.post(f"/api/runs/{run['id']}/start").raise_for_status()
    live_server.finish(run["id"])
    opened = _sockets_opened(page)
    page.goto(f"{live_server.base_url}/console?token={run['operator_token']}")
    page.wait_for_function("document.body.dataset.final === 'true'", timeout=10_000)
    assert "finished" in (page.locator("#banner").text_content() or "")
    assert page.locator("#conn").text_content() == "run finished"
    # The console backs off 0.5 s, 1 s, 2 s... between attempts: 4 s would show two more.
    tries = len(opened)
    time.sleep(4.0)
    assert len(opened) == tries == 1, opened


def test_a_console_open_when_its_run_finishes_says_so_and_stops(
    page: Any, live_server: LiveServer
) -> None:
    run = live_server.new_run(name="finishing link")
    opened = _sockets_opened(page)
    page.goto(f"{live_server.base_url}/console?token={run['operator_token']}")
    page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
    live_server.api.post(f"/api/runs/{run['id']}/start").raise_for_status()
    live_server.finish(run["id"])
    page.wait_for_function("document.body.dataset.final === 'true'", timeout=10_000)
    assert "finished" in (page.locator("#banner").text_content() or "")
    time.sleep(2.0)
    assert len(opened) == 1, opened


def test_a_reissued_link_works_and_the_old_one_is_refused(
    page: Any, live_server: LiveServer
) -> None:
    run = live_server.new_run(name="reissued link")
    fresh = live_server.api.post(f"/api/runs/{run['id']}/operator-token")
    assert fresh.status_code == 200, fresh.text
    new_token = fresh.json()["operator_token"]
    assert new_token != run["operator_token"] and fresh.json()["id"] == run["id"]
    page.goto(f"{live_server.base_url}/console?token={new_token}")
    page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
    old = page.context.new_page()
    try:
        old.goto(f"{live_server.base_url}/console?token={run['operator_token']}")
        old.wait_for_function("document.body.dataset.final === 'true'", timeout=10_000)
        assert "not valid" in (old.locator("#banner").text_content() or "")
    finally:
        old.close()
    # A finished run gets no new link.
    live_server.api.post(f"/api/runs/{run['id']}/start").raise_for_status()
    live_server.finish(run["id"])
    again = live_server.api.post(f"/api/runs/{run['id']}/operator-token")
    assert again.status_code == 409, again.text


def test_a_console_open_on_a_link_that_is_reissued_says_it_was_replaced_and_stops(
    page: Any, live_server: LiveServer
) -> None:
    run = live_server.new_run(name="replaced link")
    opened = _sockets_opened(page)
    page.goto(f"{live_server.base_url}/console?token={run['operator_token']}")
    page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
    fresh = live_server.api.post(f"/api/runs/{run['id']}/operator-token")
    assert fresh.status_code == 200, fresh.text
    # The open socket is closed by the server, and the console says why, for good.
    page.wait_for_function("document.body.dataset.final === 'true'", timeout=5_000)
    assert "replaced" in (page.locator("#banner").text_content() or "")
    assert page.locator("#conn").text_content() == "link replaced"
    time.sleep(2.0)
    assert len(opened) == 1, opened
