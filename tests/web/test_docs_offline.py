"""``/docs`` renders with no internet: every request that leaves the server is aborted."""

from __future__ import annotations

from typing import Any
from urllib.parse import urlsplit

import pytest

from tests.web.conftest import LiveServer

pytestmark = pytest.mark.browser


def test_the_api_docs_render_with_the_network_blocked(page: Any, live_server: LiveServer) -> None:
    server = urlsplit(live_server.base_url).netloc
    blocked: list[str] = []

    def only_local(route: Any) -> None:
        if urlsplit(route.request.url).netloc == server:
            route.continue_()
        else:
            blocked.append(route.request.url)
            route.abort()

    page.route("**/*", only_local)
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{live_server.base_url}/docs")
    # Swagger UI draws the API's title and one block per route group once its script ran.
    try:
        page.locator(".swagger-ui .info .title").filter(has_text="RISO console").wait_for(
            timeout=15_000
        )
    except Exception as exc:
        raise AssertionError(f"docs did not render; blocked {blocked}, errors {errors}") from exc
    assert page.locator(".opblock-tag").count() >= 5
    assert page.locator(".opblock-summary-path").filter(has_text="/api/health").count() >= 1
    assert blocked == [], f"the docs page asked the internet for {blocked}"
