"""The live 3D view rendered in headless Chromium: the arm and objects are drawn and move."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from server.config import Settings
from server.context import ServerContext
from tests.viewer.conftest import REPO_ROOT

CHROMIUM = "/usr/bin/chromium"
LAUNCH_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
]

pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(180),
    pytest.mark.skipif(
        not os.path.exists(CHROMIUM),
        reason=f"{CHROMIUM} is not installed (apt-get install chromium)",
    ),
]


def _pixels(png: bytes) -> np.ndarray:
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)


def test_live_view_draws_the_arm_and_objects_and_follows_the_arm(
    live_context: tuple[ServerContext, Settings],
) -> None:
    sync_api = pytest.importorskip("playwright.sync_api")
    pytest.importorskip("PIL")
    from server.viewer import start_viewer

    ctx, settings = live_context
    url = start_viewer(ctx, settings)
    assert url == f"http://127.0.0.1:{ctx.viewer.server.get_port()}"
    artifacts = REPO_ROOT / "artifacts"
    artifacts.mkdir(exist_ok=True)
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1100, "height": 750})
            page.goto(url)
            page.wait_for_selector("canvas", timeout=60_000)
            # Let the client receive the scene and render a few frames in software GL.
            time.sleep(6.0)
            first_png = page.screenshot(path=str(artifacts / "viewer_live_1.png"))
            first = _pixels(first_png)
            assert first.std() > 10.0, "the 3D view rendered a blank page"
            assert ctx.viewer.frames > 0 and ctx.viewer.errors == 0

            # Swing the arm about its base and close the fingers, on the loop thread.
            def move() -> None:
                sim = ctx.loop.station.backend.sim  # type: ignore[attr-defined]
                sim.q[0] += 0.9
                sim.q[3] += 0.5
                sim.width_m = 0.01

            ctx.loop.call(move)
            time.sleep(4.0)
            second = _pixels(page.screenshot(path=str(artifacts / "viewer_live_2.png")))
            changed = np.abs(second - first).max(axis=2) > 30.0
            assert changed.mean() > 0.005, "the view did not change when the arm moved"
        finally:
            browser.close()
