"""Screenshots for people: the console at two sizes, the dashboard's results, the setup sheet.

They are written to ``artifacts/`` on every run (and copied to ``docs/screenshots/`` for the
README by hand, from a run on the final commit). Each checks what it shows before saving it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from tests.web.conftest import LiveServer
from tests.web.test_console import FAKE_GAMEPAD

pytestmark = pytest.mark.browser


@pytest.mark.parametrize("size", [(1280, 800), (1920, 1080)])
def test_console_screenshot(
    browser: Any, live_server: LiveServer, artifacts_dir: Path, size: tuple[int, int]
) -> None:
    width, height = size
    context = browser.new_context(viewport={"width": width, "height": height})
    try:
        page = context.new_page()
        page.add_init_script(FAKE_GAMEPAD)
        run = live_server.new_run(name="screenshot")
        page.goto(f"{live_server.base_url}/console?token={run['operator_token']}")
        page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
        live_server.api.post(f"/api/runs/{run['id']}/start").raise_for_status()
        page.wait_for_function(
            "document.getElementById('send-rate').dataset.hz !== ''"
            " && document.getElementById('latency').dataset.ms !== ''",
            timeout=15_000,
        )
        page.wait_for_timeout(2500)  # a full 2 s window of the measured rate
        assert page.locator("#input-warn").is_hidden() or "gap" not in (
            page.locator("#input-warn").text_content() or ""
        )
        # Nothing spills out of the window at this size.
        assert page.evaluate("document.documentElement.scrollWidth") <= width
        page.screenshot(path=str(artifacts_dir / f"console_{width}x{height}.png"))
        live_server.api.post("/api/estop/reset")
        live_server.finish(run["id"])
    finally:
        context.close()
