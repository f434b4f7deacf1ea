"""The console's input with the real 3D view embedded, rendered in software (issue 14).

Headless Chromium renders WebGL with SwiftShader, as a lab PC without a GPU does. A view framed
from the console's own origin rendered in the console's process and held its main thread: the
server received under 1 input frame/s instead of 60. The view is framed from its own origin
(another port of the server: ``server/viewer/origin.py``) and the console is origin-keyed
(``Origin-Agent-Cluster``), so the view renders in another process. Here the real viewer (its
own process, the proxy, the operator's session) runs in the frame, and a held stick must reach
the server at the console's nominal rate while the view draws.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest

from server.context import ServerContext
from server.viewer.process import ViewerProcess
from tests.conftest import CHROMIUM, launch_chromium
from tests.viewer.conftest import server_with_view

pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(400),
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} is not installed"),
]

ADMIN = "viewer-input-admin-token"
#: WebGL in software, explicitly: Chromium no longer falls back to SwiftShader by itself.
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
#: The console's nominal send rate (web/console.js SEND_HZ).
SEND_HZ = 60.0
MEASURE_S = 5.0
MEASURE_WINDOWS = 3
#: The end of each window compared with the console's own 2 s rate estimate [s].
RECENT_S = 2.5

# A standard-layout pad the test drives (`window.__pad`), a count of a 4 ms timer like the
# console's poll (`__ticks`), and of drawn frames (`__frames`), in the console and in the frame
# (init scripts run in every frame).
PROBES = """
(() => {
  if (window.top === window) {
    const buttons = Array.from({length: 17}, () => ({pressed: false, touched: false, value: 0}));
    const pad = {id: "Fake standard gamepad", index: 0, connected: true, mapping: "standard",
                 axes: [0, 0, 0, 0], buttons, timestamp: 0, vibrationActuator: null};
    window.__pad = pad;
    navigator.getGamepads = () => [pad, null, null, null];
    window.__ticks = 0;
    setInterval(() => { window.__ticks += 1; }, 4);
  }
  window.__frames = 0;
  const count = () => { window.__frames += 1; requestAnimationFrame(count); };
  requestAnimationFrame(count);
})();
"""


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[ServerContext, str, httpx.Client, dict[str, Any]]]:
    with server_with_view(tmp_path, ADMIN, "view") as view:
        yield view.ctx, view.base_url, view.api, view.run
        view.api.post("/api/estop/reset")
        if view.api.get(f"/api/runs/{view.run['id']}").json()["status"] == "running":
            view.api.post(f"/api/runs/{view.run['id']}/finish")


def test_a_held_stick_reaches_the_server_on_its_own_clock_with_the_real_view_on(
    served: tuple[ServerContext, str, httpx.Client, dict[str, Any]], playwright_driver: Any
) -> None:
    ctx, base_url, api, run = served
    viewer = ctx.viewer
    assert isinstance(viewer, ViewerProcess)
    with launch_chromium(playwright_driver, LAUNCH_ARGS) as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.add_init_script(PROBES)
        page.goto(f"{base_url}/console?token={run['operator_token']}",
                  wait_until="domcontentloaded")  # fmt: skip
        page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
        api.post(f"/api/runs/{run['id']}/start").raise_for_status()

        # The real view, framed from its own origin: this host, another port.
        frame_el = page.wait_for_selector("#viewer:not(.hidden)", timeout=60_000)
        assert frame_el is not None
        src = urlsplit(frame_el.get_attribute("src") or "")
        console = urlsplit(base_url)
        assert (src.hostname, src.port) == (console.hostname, int(ctx_view_port(api, base_url)))
        assert src.port != console.port, "the view must not share the console's origin"
        frame = frame_el.content_frame()
        assert frame is not None
        frame.wait_for_selector("canvas", timeout=90_000)
        assert frame.evaluate("!!document.createElement('canvas').getContext('webgl2')"), (
            "no WebGL in the frame: the view would not render at all"
        )
        # The operator's client is on the viewer and the scene has arrived and is drawing.
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline:
            status = viewer.status()
            if any(c["role"] == "operator" for c in status["clients"]) and status["live_tcp_m"]:
                break
            time.sleep(0.5)
        else:
            raise AssertionError(f"no operator client reached the viewer: {viewer.status()}")
        time.sleep(5.0)

        start_x_m = api.get(f"/api/runs/{run['id']}/state").json()["ee"][0]
        page.evaluate("window.__pad.axes[1] = -1")
        time.sleep(1.0)
        loop = ctx.loop
        # Up to three windows, the best counts: a window in which other processes starved the
        # whole machine says nothing about rendering, while a console starved by its own view
        # (0.7-0.9 frames/s when the view shared its origin) fails every window. The floor is a
        # third of the nominal rate, a frame every 50 ms: the nominal rate itself is what the
        # machine gives (59.4-61.2 here, `riso bench --only console`), not something a test on a
        # shared CI machine can assert (tests/web/test_console_input.py says why).
        floor_hz = SEND_HZ / 3
        windows: list[str] = []
        best: tuple[float, float, dict[str, Any]] | None = None
        for _ in range(MEASURE_WINDOWS):
            frames0, t0 = loop.input_frames, time.monotonic()
            ticks0 = page.evaluate("window.__ticks")
            drawn0 = frame.evaluate("window.__frames")
            time.sleep(MEASURE_S - RECENT_S)
            frames_recent, t_recent = loop.input_frames, time.monotonic()
            time.sleep(RECENT_S)
            frames1, t1 = loop.input_frames, time.monotonic()
            ticks1 = page.evaluate("window.__ticks")
            drawn1 = frame.evaluate("window.__frames")
            shown = page.evaluate(
                """() => ({hz: Number(document.getElementById('send-rate').dataset.hz),
                           warning: document.getElementById('input-warn').textContent})"""
            )
            elapsed_s = t1 - t0
            rate_hz = (frames1 - frames0) / elapsed_s
            recent_hz = (frames1 - frames_recent) / (t1 - t_recent)
            timer_hz = (ticks1 - ticks0) / elapsed_s
            view_fps = (drawn1 - drawn0) / elapsed_s
            windows.append(
                f"{rate_hz:.1f} input frames/s (timer {timer_hz:.0f}/s, view {view_fps:.2f} "
                f"frames/s, load {os.getloadavg()[0]:.1f}; the console showed {shown['hz']:.1f})"
            )
            print(f"server received {windows[-1]}")
            if drawn1 > drawn0 and (best is None or rate_hz > best[0]):
                best = (rate_hz, recent_hz, shown)
            if drawn1 > drawn0 and rate_hz >= 0.95 * SEND_HZ:
                break
        assert best is not None, "the view drew nothing while the input was measured"
        rate_hz, recent_hz, shown = best
        assert rate_hz >= floor_hz, "with the view on: " + "; ".join(windows)
        # The console shows the rate it really sends (its own 2 s estimate against the server's
        # count over the window's last RECENT_S), and warns exactly when that is below its
        # threshold.
        assert shown["hz"] == pytest.approx(recent_hz, rel=0.3), (shown, recent_hz, windows)
        says_slow = "input sent at" in shown["warning"]
        assert says_slow == (shown["hz"] < 0.9 * SEND_HZ), shown
        # The frames drove the arm (forward, until the workspace's edge stops it).
        end_x_m = api.get(f"/api/runs/{run['id']}/state").json()["ee"][0]
        assert end_x_m - start_x_m > 0.05, "the held stick must drive the arm forward"


def ctx_view_port(api: httpx.Client, base_url: str) -> int:
    """The view's port as the server hands it out (a session's ``view_url``)."""
    resp = api.post(f"{base_url}/viewer/session")
    resp.raise_for_status()
    port = urlsplit(resp.json()["view_url"]).port
    assert port is not None
    return port
