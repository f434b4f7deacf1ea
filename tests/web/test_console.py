"""The operator console in headless Chromium: gamepad or keyboard drive the arm; e-stop stops it."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.web.conftest import LiveServer

pytestmark = pytest.mark.browser

# A standard-layout pad whose left stick is held fully forward (axis 1 = −1), from page load on.
FAKE_GAMEPAD = """
(() => {
  const buttons = Array.from({length: 17}, () => ({pressed: false, touched: false, value: 0}));
  const pad = {id: "Fake standard gamepad", index: 0, connected: true, mapping: "standard",
               axes: [0, -1, 0, 0], buttons, timestamp: 0, vibrationActuator: null};
  navigator.getGamepads = () => [pad, null, null, null];
})();
"""


@pytest.fixture
def run(live_server: LiveServer) -> Iterator[dict[str, Any]]:
    """A ready run; whatever a test leaves running is finished so that the next can start."""
    created = live_server.new_run()
    yield created
    live_server.api.post("/api/estop/reset")
    status = live_server.api.get(f"/api/runs/{created['id']}").json()["status"]
    if status == "running":
        live_server.finish(created["id"])


def _open_console(page: Any, live_server: LiveServer, run: dict[str, Any]) -> None:
    page.goto(f"{live_server.base_url}/console?token={run['operator_token']}")
    page.wait_for_function("document.getElementById('conn').textContent === 'connected'")


def _start(live_server: LiveServer, run: dict[str, Any], page: Any) -> None:
    live_server.api.post(f"/api/runs/{run['id']}/start").raise_for_status()
    page.wait_for_function(
        "document.getElementById('run-status').textContent === 'run in progress'"
    )


def _ee_x(page: Any) -> float:
    return float(page.locator("#ee-x").get_attribute("data-value"))


def _x_after(page: Any, seconds: float) -> tuple[float, float]:
    before = _ee_x(page)
    time.sleep(seconds)
    return before, _ee_x(page)


def test_gamepad_left_stick_forward_moves_the_arm_forward(
    page: Any, live_server: LiveServer, run: dict[str, Any], artifacts_dir: Path
) -> None:
    page.add_init_script(FAKE_GAMEPAD)
    _open_console(page, live_server, run)
    # The page settles on its input source after its first animation frames.
    page.wait_for_function(
        "document.getElementById('input-source').textContent === 'input: gamepad'", timeout=10_000
    )
    _start(live_server, run, page)
    page.wait_for_function("document.getElementById('ee-x').dataset.value !== undefined")
    before, after = _x_after(page, 1.0)
    assert after > before + 0.02, f"x went from {before} to {after} with the stick forward"
    page.screenshot(path=str(artifacts_dir / "console.png"))


def test_keyboard_w_moves_the_arm_forward(page: Any, live_server: LiveServer) -> None:
    # Human condition: in Shared mode the robot assists on its own with no key held.
    run = live_server.new_run(condition="human")
    try:
        _keyboard_drives(page, live_server, run)
    finally:
        if live_server.api.get(f"/api/runs/{run['id']}").json()["status"] == "running":
            live_server.finish(run["id"])


def _keyboard_drives(page: Any, live_server: LiveServer, run: dict[str, Any]) -> None:
    _open_console(page, live_server, run)
    # The page settles on its input source after its first animation frames.
    page.wait_for_function(
        "document.getElementById('input-source').textContent === 'input: keyboard'", timeout=10_000
    )
    _start(live_server, run, page)
    page.wait_for_function("document.getElementById('ee-x').dataset.value !== undefined")
    idle_before, idle_after = _x_after(page, 0.5)
    assert abs(idle_after - idle_before) < 0.005, "the arm moved with no key held"
    page.keyboard.down("w")
    before, after = _x_after(page, 1.0)
    page.keyboard.up("w")
    assert after > before + 0.02, f"x went from {before} to {after} with W held"


def test_estop_button_stops_the_arm(
    page: Any, live_server: LiveServer, run: dict[str, Any]
) -> None:
    page.add_init_script(FAKE_GAMEPAD)
    _open_console(page, live_server, run)
    _start(live_server, run, page)
    page.wait_for_function("document.getElementById('ee-x').dataset.value !== undefined")
    before, moving = _x_after(page, 0.5)
    assert moving > before + 0.01, "the arm should move before the e-stop"
    page.get_by_role("button", name="E-STOP").click()
    page.wait_for_function("document.body.dataset.estop === 'true'")
    stopped, later = _x_after(page, 0.7)
    assert abs(later - stopped) < 0.002, f"x kept changing after the e-stop: {stopped} → {later}"
    assert page.locator("#banner").is_visible()
    state = live_server.api.get(f"/api/runs/{run['id']}/state").json()
    assert state["estop"] is True


def test_hidden_tab_stops_sending(page: Any, live_server: LiveServer, run: dict[str, Any]) -> None:
    page.add_init_script(FAKE_GAMEPAD)
    _open_console(page, live_server, run)
    _start(live_server, run, page)
    page.wait_for_function("document.getElementById('ee-x').dataset.value !== undefined")
    # Chromium cannot hide a headless tab on request: fake the page visibility and its event.
    page.evaluate(
        """() => {
        Object.defineProperty(document, 'hidden', {configurable: true, get: () => true});
        Object.defineProperty(document, 'visibilityState',
                              {configurable: true, get: () => 'hidden'});
        document.dispatchEvent(new Event('visibilitychange'));
    }"""
    )
    page.wait_for_function("document.getElementById('banner').textContent.includes('hidden')")
    time.sleep(0.4)
    stopped, later = _x_after(page, 0.7)
    assert abs(later - stopped) < 0.002, f"x kept changing with the tab hidden: {stopped} → {later}"


def _expected_map(scene: Any) -> dict[str, Any]:
    """Where the console must draw a scene: its viewBox and the table's and bin's rectangles
    (one unit a centimetre, x forward drawn up, y left drawn left, a 5 cm margin, the arm's
    base at the origin inside the map)."""
    areas = (scene.table, scene.bin)
    x_min = min(0.0, *(a.x_min for a in areas))
    x_max = max(a.x_max for a in areas) + 0.05
    y_min = min(a.y_min for a in areas) - 0.05
    y_max = max(0.0, *(a.y_max for a in areas)) + 0.05

    def rect(a: Any) -> tuple[float, float, float, float]:
        return ((y_max - a.y_max) * 100, (x_max - a.x_max) * 100,
                (a.y_max - a.y_min) * 100, (a.x_max - a.x_min) * 100)  # fmt: skip

    return {"view": ((y_max - y_min) * 100, (x_max - x_min) * 100),
            "table": rect(scene.table), "bin": rect(scene.bin)}  # fmt: skip


def _drawn_map(page: Any) -> dict[str, Any]:
    page.wait_for_selector("#map rect.bin", state="attached")
    drawn = page.evaluate(
        """() => {
        const r = (cls) => { const e = document.querySelector(`#map rect.${cls}`);
          return ["x", "y", "width", "height"].map((k) => Number(e.getAttribute(k))); };
        const v = document.getElementById("map").getAttribute("viewBox").split(" ").map(Number);
        return {view: [v[2], v[3]], table: r("table"), bin: r("bin")};
    }"""
    )
    return {key: tuple(value) for key, value in drawn.items()}


def _assert_drawn(drawn: dict[str, Any], expected: dict[str, Any]) -> None:
    # The viewBox is written with two decimals (centimetres): 0.01 is its resolution.
    for key, value in expected.items():
        assert drawn[key] == pytest.approx(value, abs=0.011), (key, drawn, expected)


def test_the_map_draws_the_scene_the_server_sends(
    page: Any, live_server: LiveServer, run: dict[str, Any]
) -> None:
    from riso_control.scene import Box2, SceneGeometry

    ctx = live_server.ctx
    original = ctx.scene
    _open_console(page, live_server, run)
    _assert_drawn(_drawn_map(page), _expected_map(original))
    # Another station's table: larger, and its bin on the other side. A console that connects
    # now draws that one, so the console keeps no geometry of its own.
    moved = SceneGeometry(table=Box2(0.25, 0.95, -0.5, 0.3), bin=Box2(0.35, 0.6, 0.35, 0.55))
    ctx.scene = moved
    try:
        other = page.context.new_page()
        try:
            # A second tab of the run (it opens as a viewer): the map is drawn all the same.
            other.goto(f"{live_server.base_url}/console?token={run['operator_token']}")
            drawn = _drawn_map(other)
        finally:
            other.close()
    finally:
        ctx.scene = original
    _assert_drawn(drawn, _expected_map(moved))
    assert drawn["bin"] != pytest.approx(_expected_map(original)["bin"], abs=1.0)
