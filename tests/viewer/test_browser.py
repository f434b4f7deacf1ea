"""The console's 3D view in headless Chromium (SwiftShader): through the server's port, the arm
and gripper in view at 1280×800 and nothing of the page or of viser's panel over the gripper."""

from __future__ import annotations

import io
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.context import ServerContext
from server.viewer.process import ViewerProcess
from tests.conftest import CHROMIUM, launch_chromium
from tests.viewer.conftest import REPO_ROOT, server_with_view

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
ADMIN = "viewer-browser-admin-token"
#: What lies at viewport point [x, y] of viser's page, top first: tag.class for each element,
#: then the canvas's rectangle.
INNER_AT_POINT_JS = """([x, y]) => {
  const name = (e) => e.tagName + "." + String(e.className || "").slice(0, 40);
  const rect = document.querySelector("canvas")?.getBoundingClientRect();
  const at = document.elementsFromPoint(x, y).slice(0, 4).map(name).join(" > ");
  return at + (rect ? ` (canvas at ${rect.x},${rect.y} ${rect.width}x${rect.height})` : "");
}"""

pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(300),
    pytest.mark.skipif(
        not os.path.exists(CHROMIUM),
        reason=f"{CHROMIUM} is not installed (apt-get install chromium)",
    ),
]


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)


def project(point_m: np.ndarray, camera: dict[str, Any], width_px: float,
            height_px: float) -> tuple[float, float]:  # fmt: skip
    """Where a base-frame point appears in a viewport: viser's perspective camera (+z up,
    vertical field of view ``fov_rad``), pixels from the viewport's top left."""
    position = np.array(camera["position"])
    forward = np.array(camera["look_at"]) - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    d = np.asarray(point_m) - position
    depth = float(d @ forward)
    assert depth > 0, "the point is behind the camera"
    half = math.tan(0.5 * float(camera["fov_rad"]))
    ndc_x = float(d @ right) / (depth * half * width_px / height_px)
    ndc_y = float(d @ up) / (depth * half)
    return (ndc_x + 1.0) * 0.5 * width_px, (1.0 - ndc_y) * 0.5 * height_px


@pytest.fixture
def console_server(tmp_path: Path) -> Iterator[tuple[ServerContext, str, str, Any]]:
    with server_with_view(tmp_path, ADMIN, "browser") as served:
        yield served.ctx, served.base_url, served.run["operator_token"], served.app


def test_the_consoles_3d_view_shows_the_gripper_uncovered_at_1280x800(
    console_server: tuple[ServerContext, str, str, Any], playwright_driver: Any
) -> None:
    pytest.importorskip("PIL")
    ctx, base_url, operator_token, app = console_server
    viewer = ctx.viewer
    assert isinstance(viewer, ViewerProcess)
    artifacts = REPO_ROOT / "artifacts"
    artifacts.mkdir(exist_ok=True)
    # WebGL in software: its own Chromium from the session's Playwright driver.
    with launch_chromium(playwright_driver, LAUNCH_ARGS) as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(f"{base_url}/console?token={operator_token}")
        frame_el = page.wait_for_selector("#viewer:not(.hidden)", timeout=60_000)
        assert frame_el is not None
        src = frame_el.get_attribute("src") or ""
        # From the view's own origin (this host, the server's second port), and the token is
        # not in the frame's address.
        view_origin = f"http://127.0.0.1:{app.state.view_port}"
        assert src.startswith(f"{view_origin}/viewer/enter/") and operator_token not in src
        frame = frame_el.content_frame()
        assert frame is not None
        frame.wait_for_selector("canvas", timeout=90_000)

        # The operator's client is connected and its camera follows the gripper.
        deadline = time.monotonic() + 90.0
        client = None
        while time.monotonic() < deadline:
            status = viewer.status()
            ops = [c for c in status["clients"] if c["role"] == "operator"]
            if ops and status["live_tcp_m"] is not None:
                client = ops[0]
                if np.linalg.norm(np.array(client["camera"]["look_at"])
                                  - np.array([0.45, -0.1, 0.15])) > 1e-3:  # fmt: skip
                    break
            time.sleep(0.5)
        assert client is not None, "no operator client reached the viewer"
        assert client["controls"] == [], "the operator was given replay controls"
        time.sleep(8.0)  # software GL: let the scene arrive and a few frames render
        status = viewer.status()
        client = next(c for c in status["clients"] if c["role"] == "operator")
        tcp = np.array(status["live_tcp_m"])
        box = frame_el.bounding_box()
        assert box is not None
        u, v = project(tcp, client["camera"], box["width"], box["height"])
        assert 0.1 * box["width"] < u < 0.9 * box["width"], (u, box)
        assert 0.1 * box["height"] < v < 0.9 * box["height"], (v, box)

        # Nothing covers the gripper: not the console's own elements, not viser's panel.
        top = page.evaluate("([x, y]) => document.elementFromPoint(x, y)?.id",
                            [box["x"] + u, box["y"] + v])  # fmt: skip
        assert top == "viewer", f"the console covers the gripper with #{top}"
        # Polled, up to 30 s: on a slow host viser's page was still laying itself out after the
        # wait above (a DIV at the point once in a .ci/run here). A covering that stays fails,
        # named with what lies at the point and where the canvas is.
        deadline = time.monotonic() + 30.0
        while True:
            inner = frame.evaluate(INNER_AT_POINT_JS, [u, v])
            if inner.startswith("CANVAS") or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert inner.startswith("CANVAS"), f"viser's page covers the gripper: {inner}"

        first_png = page.screenshot(path=str(artifacts / "console_viewer_1280x800.png"))
        first = _pixels(first_png)
        assert first.std() > 10.0, "the console rendered a blank page"

        # The gripper is really drawn there: full vacuum on the pads turns them from grey to
        # blue (the controller holds the setpoint, the simulated regulator follows it).
        def vacuum() -> None:
            from riso_control.physics import PadParams

            controller = ctx.loop.station.controller
            controller.pressure_setpoint_psi = PadParams().pressure_min_psi

        ctx.loop.call(vacuum)
        x0, y0 = int(box["x"] + u), int(box["y"] + v)
        r = 70
        region = (slice(max(y0 - r, 0), y0 + r), slice(max(x0 - r, 0), x0 + r))
        # Until the pads have turned, up to 60 s: the regulator's pressure reaches the viewer's
        # process and software GL draws it, each at the pace of the host's load (8 s, a fixed
        # wait, was overrun once in make test on a slow day).
        deadline = time.monotonic() + 60.0
        changed_share = 0.0
        while changed_share <= 0.005 and time.monotonic() < deadline:
            time.sleep(1.0)
            second = _pixels(page.screenshot())
            changed = np.abs(second[region] - first[region]).max(axis=2) > 30.0
            changed_share = float(changed.mean())
        pressure_psi = ctx.loop.station.state.pressure_psi
        assert changed_share > 0.005, (
            f"the gripper's pads did not change colour (regulator at {pressure_psi:.2f} psi)"
        )

        # The console's Top-down toggle turns this operator's camera to look straight down.
        page.click("#view-top")
        deadline = time.monotonic() + 30.0
        down = 0.0
        while time.monotonic() < deadline:
            cam = next(c for c in viewer.status()["clients"]
                       if c["role"] == "operator")["camera"]  # fmt: skip
            forward = np.array(cam["look_at"]) - np.array(cam["position"])
            down = float(-forward[2] / np.linalg.norm(forward))
            if down > 0.99:
                break
            time.sleep(0.3)
        pressed = page.get_attribute("#view-top", "aria-pressed")
        assert down > 0.99, f"the camera did not turn top-down ({down:.3f}, {pressed})"
        page.screenshot(path=str(artifacts / "console_viewer_1280x800_top.png"))


def test_the_dashboard_opens_the_3d_view_with_replay_for_the_experimenter(
    console_server: tuple[ServerContext, str, str, Any], playwright_driver: Any
) -> None:
    ctx, base_url, _, app = console_server
    viewer = ctx.viewer
    assert isinstance(viewer, ViewerProcess)
    with launch_chromium(playwright_driver, LAUNCH_ARGS) as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(f"{base_url}/dashboard")
        page.get_by_label("Admin token").fill(ADMIN)
        page.get_by_role("button", name="Sign in").click()
        page.get_by_role("button", name="Show 3D view").click()

        frame_el = page.wait_for_selector("#dash-viewer", state="visible", timeout=60_000)
        assert frame_el is not None
        src = frame_el.get_attribute("src") or ""
        # From the view's own origin, and the admin token is not in the frame's address.
        assert src.startswith(f"http://127.0.0.1:{app.state.view_port}/viewer/enter/")
        assert ADMIN not in src
        frame = frame_el.content_frame()
        assert frame is not None
        frame.wait_for_selector("canvas", timeout=90_000)

        # The viewer knows this browser as the admin and gave it the replay controls; its
        # panel shows the Replay folder.
        deadline = time.monotonic() + 90.0
        admins: list[dict[str, Any]] = []
        while time.monotonic() < deadline:
            admins = [c for c in viewer.status()["clients"] if c["role"] == "admin"]
            if admins and admins[0]["controls"]:
                break
            time.sleep(0.5)
        assert admins, "the dashboard's view never reached the viewer"
        assert {"runs", "play", "time"} <= set(admins[0]["controls"]), admins[0]
        frame.get_by_text("Replay", exact=True).first.wait_for(timeout=60_000)
        time.sleep(6.0)  # software GL: let the panel and a few frames draw for the screenshot
        page.screenshot(path=str(REPO_ROOT / "artifacts" / "dashboard_viewer_1280x800.png"))

        # Hiding the view unloads it: its client leaves the viewer (no rendering left behind).
        page.get_by_role("button", name="Hide 3D view").click()
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            if not any(c["role"] == "admin" for c in viewer.status()["clients"]):
                break
            time.sleep(0.3)
        assert not any(c["role"] == "admin" for c in viewer.status()["clients"])
        assert page.locator("#dash-view").is_hidden()
