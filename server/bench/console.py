"""The console's input rate while a 3D view renders as hard as it can: ``console_input_hz``.

The figure issue 14 asked of the console (input at ≥ 95 % of its 60 frames/s while the
embedded 3D view renders in software) is a property of the machine as much as of the page, so
it is measured here, not asserted by a test: the browser tests check what no load can fake
(tests/web/test_console_input.py). Headless Debian Chromium (SwiftShader) opens the real
console of a real server; the embedded view is a WebGL page on another origin that renders a
full-window shader many times per frame; a scripted pad holds the stick forward. The figure is
the median, over several windows, of the input frames per second the server's loop received.

Needs the dev extras (Playwright) and Debian's ``chromium``; nothing is downloaded.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from server.bench.clients import client_limits

#: Debian's Chromium (the browser tests use the same binary and flags).
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = (
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
)


def controlled_gamepad_script(*, slow_frames: bool) -> str:
    """A page script: a standard-layout pad driven from page scripts (``window.__pad``,
    ``window.__press``) and a count of the page's drawn frames (``window.__frames``).

    With ``slow_frames`` the console's own drawing is held to one frame a second (the issue's
    software-rendered rate), so that any input that waited for a frame would arrive at 1/s.
    """
    slow = (
        "const raf = window.requestAnimationFrame.bind(window);\n"
        "  window.requestAnimationFrame = (cb) => setTimeout(() => raf(cb), 1000);\n"
        if slow_frames
        else ""
    )
    return f"""
(() => {{
  const buttons = Array.from({{length: 17}}, () => ({{pressed: false, touched: false, value: 0}}));
  const pad = {{id: "Fake standard gamepad", index: 0, connected: true, mapping: "standard",
               axes: [0, 0, 0, 0], buttons, timestamp: 0, vibrationActuator: null}};
  window.__pad = pad;
  window.__press = (i, v) => {{
    pad.buttons[i] = {{pressed: v >= 0.5, touched: v > 0, value: v}};
  }};
  navigator.getGamepads = () => [pad, null, null, null];
  {slow}window.__frames = 0;
  const count = () => {{ window.__frames += 1; requestAnimationFrame(count); }};
  requestAnimationFrame(count);
}})();
"""


#: A "3D view" that renders as hard as it can in software: a full-window fragment shader with a
#: long loop, drawn twice per animation frame.
STRESS_VIEWER = """<!doctype html><html><body style="margin:0">
<canvas id="c" width="1920" height="1080" style="width:100vw;height:100vh"></canvas>
<script>
const gl = document.getElementById("c").getContext("webgl");
const vs = "attribute vec2 p; void main(){gl_Position=vec4(p,0.,1.);}";
const fs = "precision highp float; uniform float t; void main(){ vec2 u=gl_FragCoord.xy*0.001;"
  + " float a=0.; for(int i=0;i<40;i++){a+=sin(u.x*float(i)+t)*cos(u.y*float(i)-t);}"
  + " gl_FragColor=vec4(fract(a),0.3,0.5,1.);}";
function sh(type, src) {
  const s = gl.createShader(type); gl.shaderSource(s, src); gl.compileShader(s); return s;
}
const prog = gl.createProgram();
gl.attachShader(prog, sh(gl.VERTEX_SHADER, vs)); gl.attachShader(prog, sh(gl.FRAGMENT_SHADER, fs));
gl.linkProgram(prog); gl.useProgram(prog);
const buf = gl.createBuffer(); gl.bindBuffer(gl.ARRAY_BUFFER, buf);
gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1,-1,1,-1,-1,1,1,1]), gl.STATIC_DRAW);
const loc = gl.getAttribLocation(prog, "p"); gl.enableVertexAttribArray(loc);
gl.vertexAttribPointer(loc, 2, gl.FLOAT, false, 0, 0);
const tl = gl.getUniformLocation(prog, "t");
function draw(t) {
  for (let k = 0; k < 2; k++) {
    gl.uniform1f(tl, t * 0.001 + k); gl.drawArrays(gl.TRIANGLE_STRIP, 0, 4);
  }
  requestAnimationFrame(draw);
}
requestAnimationFrame(draw);
</script></body></html>"""


def stress_viewer_url(base_url: str) -> str:
    """The stress view's address: the server's host on another port (another origin, as the
    real 3D view has); the browser's route answers it, nothing listens there."""
    port = int(base_url.rsplit(":", 1)[1])
    return f"http://127.0.0.1:{port + 1 if port < 65535 else port - 1}/stress-viewer"


def _new_run(api: httpx.Client) -> dict[str, Any]:
    """A study, a participant and its first run (ready, with its operator token)."""
    study = api.post("/api/studies", json={"name": "bench", "protocol": "riso-2023"})
    study_id = study.raise_for_status().json()["id"]
    part = api.post(f"/api/studies/{study_id}/participants", json={"code": "P01"})
    participant = part.raise_for_status().json()
    run = api.post(
        f"/api/participants/{participant['id']}/runs",
        json={"condition": participant["next_condition"]},
    )
    return dict(run.raise_for_status().json())


def _measure(page: Any, ctx: Any, windows: int, window_s: float) -> tuple[float, float]:
    """Median frames/s the loop received and the page drew, over ``windows`` windows."""
    rates, draws = [], []
    for _ in range(windows):
        f0, d0, t0 = ctx.loop.input_frames, page.evaluate("window.__frames"), time.monotonic()
        time.sleep(window_s)
        f1, d1, t1 = ctx.loop.input_frames, page.evaluate("window.__frames"), time.monotonic()
        rates.append((f1 - f0) / (t1 - t0))
        draws.append((d1 - d0) / (t1 - t0))
    return statistics.median(rates), statistics.median(draws)


def bench_console_input(windows: int = 5, window_s: float = 4.0) -> tuple[float, float]:
    """(median input frames/s the loop received, median frames/s the console drew).

    Raises:
        RuntimeError: without Playwright or Debian's Chromium.
    """
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        raise RuntimeError("console_input_hz needs the dev extras (Playwright)") from exc
    if not Path(CHROMIUM).exists():
        raise RuntimeError(f"console_input_hz needs Debian's chromium at {CHROMIUM}")
    from server.app import create_app
    from server.bench.loop import serve_in_thread
    from server.config import Settings
    from server.context import build_context

    admin = "bench-console-admin-token"
    with tempfile.TemporaryDirectory(prefix="riso-bench-console-") as directory:
        database_url = f"sqlite:///{Path(directory) / 'riso.sqlite3'}"
        settings = Settings(data_dir=Path(directory), admin_token=admin, database_url=database_url)
        ctx = build_context(settings)
        try:
            app = create_app(settings, context=ctx)
            headers = {"Authorization": f"Bearer {admin}"}
            with (
                serve_in_thread(app) as base_url,
                httpx.Client(
                    limits=client_limits(), base_url=base_url, headers=headers, timeout=60.0
                ) as api,
                sync_playwright() as pw,
            ):
                run = _new_run(api)
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=list(CHROMIUM_ARGS))
                try:
                    page = browser.new_context(viewport={"width": 1280, "height": 800}).new_page()
                    viewer_url = stress_viewer_url(base_url)
                    page.route(
                        viewer_url,
                        lambda route: route.fulfill(
                            status=200, content_type="text/html", body=STRESS_VIEWER
                        ),
                    )
                    page.add_init_script(controlled_gamepad_script(slow_frames=False))
                    page.goto(
                        f"{base_url}/console?token={run['operator_token']}&viewer={viewer_url}",
                        wait_until="domcontentloaded",
                    )
                    page.wait_for_function(
                        "document.getElementById('conn').textContent === 'connected'"
                    )
                    api.post(f"/api/runs/{run['id']}/start").raise_for_status()
                    page.evaluate("window.__pad.axes[1] = -1")
                    time.sleep(1.0)
                    figures = _measure(page, ctx, windows, window_s)
                    page.evaluate("window.__pad.axes[1] = 0")
                    api.post(f"/api/runs/{run['id']}/finish").raise_for_status()
                finally:
                    browser.close()
        finally:
            ctx.close()
    return figures
