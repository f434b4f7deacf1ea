"""One controlling console per run (issue 13 §2), with real sockets against the served app.

The server is the whole thing (``build_context``, the 100 Hz loop on its thread, uvicorn on a
loopback port); the consoles are ``websockets`` clients, as browsers would be.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from riso_control.input_mapping import BUTTON_LB
from server.app import create_app
from server.bench.clients import client_limits
from server.bench.loop import gamepad_frame, serve_in_thread
from server.context import ServerContext
from tests.server.api_fixtures import AUTH, server_context
from tests.server.test_operator_ws import FORWARD, NEUTRAL, Operator, _seq, wait_until

pytestmark = pytest.mark.timeout(120)


@dataclass
class Lab:
    ctx: ServerContext
    api: httpx.Client
    ws_base: str
    http_base: str
    running: dict[str, Any]
    ready: dict[str, Any]

    def console(self, run: dict[str, Any], **kwargs: Any) -> Operator:
        url = f"{self.ws_base}/ws/operator?token={run['operator_token']}"
        return Operator(connect(url, open_timeout=5, **kwargs))


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    """A running run (participant P02) and the next participant's ready run (P01)."""
    with server_context("sqlite", Path(tmp_path_factory.mktemp("consoles"))) as ctx:
        app = create_app(ctx.settings, context=ctx)
        with serve_in_thread(app) as base_url, httpx.Client(
            limits=client_limits(), base_url=base_url, headers=AUTH, timeout=30.0
        ) as api:  # fmt: skip
            study = api.post("/api/studies", json={"name": "consoles"}).json()
            p1 = api.post(f"/api/studies/{study['id']}/participants", json={"code": "P01"}).json()
            p2 = api.post(f"/api/studies/{study['id']}/participants", json={"code": "P02"}).json()
            ready = api.post(
                f"/api/participants/{p1['id']}/runs", json={"condition": p1["condition_order"][0]}
            ).json()
            running = api.post(
                f"/api/participants/{p2['id']}/runs", json={"condition": p2["condition_order"][0]}
            ).json()
            assert api.post(f"/api/runs/{running['id']}/start").json()["status"] == "running"
            yield Lab(ctx, api, base_url.replace("http", "ws"), base_url, running, ready)


def _moving(lab: Lab) -> bool:
    tick = lab.ctx.loop.view.tick
    return tick is not None and any(abs(v) > 1e-6 for v in tick.record.a)


def _role(op: Operator, timeout_s: float = 2.0) -> dict[str, Any]:
    wait_until(lambda: bool(op.controls), "a control message", timeout_s)
    return op.controls[-1]


@pytest.fixture(autouse=True)
def _at_rest(lab: Lab) -> Iterator[None]:
    yield
    wait_until(lambda: not _moving(lab), "the arm to stop", 3.0)
    wait_until(lambda: lab.ctx.loop.sockets_of_run(lab.running["id"]) == 0, "sockets closed")


def test_a_ready_runs_socket_cannot_stop_or_slow_the_running_run(lab: Lab) -> None:
    a = lab.console(lab.running)
    intruder = lab.console(lab.ready)
    try:
        assert _role(a)["role"] == "controller"
        # The ready run's socket controls its own run, which is not on the robot.
        assert _role(intruder)["role"] == "controller"
        intruder.ws.send(
            json.dumps({"type": "status", "visible": False, "gamepad_connected": False})
        )
        n0 = len(a.states)
        end_s = time.monotonic() + 1.0
        next_a_s = time.monotonic()
        while time.monotonic() < end_s:
            # A centred stick at 200 frames/s from the intruder, A's forward stick at 60 Hz.
            intruder.ws.send(gamepad_frame(next(_seq), NEUTRAL))
            if time.monotonic() >= next_a_s:
                a.ws.send(gamepad_frame(next(_seq), FORWARD))
                next_a_s += 1 / 60
            time.sleep(1 / 200)
        states = [s for _, s in a.states[n0:] if s["run_status"] == "running"]
        fresh = sum(s["input_fresh"] for s in states[5:]) / max(1, len(states[5:]))
        assert fresh >= 0.9, f"A's input was fresh in only {fresh:.0%} of its states"
        # The arm went forward the whole time (a frozen run would not move at all).
        moved_m = states[-1]["ee"][0] - states[0]["ee"][0]
        assert moved_m > 0.05, f"the running run moved {moved_m:.3f} m: the intruder froze it"
        status = lab.api.get("/api/loop").json()
        assert status["console_connected"] is True
    finally:
        a.close()
        intruder.close()


def test_closing_one_of_two_tabs_leaves_the_other_in_control(lab: Lab) -> None:
    first = lab.console(lab.running)
    assert _role(first) == {"type": "control", "role": "controller", "reason": "connected"}
    second = lab.console(lab.running)
    try:
        assert _role(second) == {"type": "control", "role": "viewer", "reason": "connected"}
        # The viewer's stick moves nothing.
        second.hold(FORWARD, 0.4)
        assert not _moving(lab)
        # The viewer tab closes: the first one still drives, and is not frozen.
        second.close()
        first.hold(FORWARD, 0.4)
        assert _moving(lab)
        first.hold(NEUTRAL, 0.1)
        # Now the other way: the controlling tab closes, the remaining one takes control.
        second = lab.console(lab.running)
        assert _role(second)["role"] == "viewer"
        first.close()
        wait_until(lambda: second.controls[-1]["role"] == "controller", "control to pass")
        assert second.controls[-1]["reason"] == "granted"
        second.hold(FORWARD, 0.4)
        assert _moving(lab), "the remaining tab was left frozen"
    finally:
        first.close()
        second.close()


def test_a_second_console_takes_over_only_by_asking_and_the_first_is_told(lab: Lab) -> None:
    first = lab.console(lab.running)
    second = lab.console(lab.running)
    try:
        assert _role(first)["role"] == "controller"
        assert _role(second)["role"] == "viewer"
        second.ws.send(json.dumps({"type": "takeover"}))
        wait_until(lambda: first.controls[-1]["role"] == "viewer", "the first to be told")
        assert first.controls[-1]["reason"] == "taken_over"
        wait_until(lambda: second.controls[-1]["role"] == "controller", "the second's control")
        assert second.controls[-1]["reason"] == "granted"
        first.hold(FORWARD, 0.4)
        assert not _moving(lab), "a console whose control was taken over still drives"
        second.hold(FORWARD, 0.4)
        assert _moving(lab)
    finally:
        first.close()
        second.close()


def test_sockets_per_run_are_limited_and_a_foreign_origin_is_refused(lab: Lab) -> None:
    limit = lab.ctx.settings.max_sockets_per_run
    opened = [lab.console(lab.running) for _ in range(limit)]
    try:
        wait_until(lambda: all(op.controls for op in opened), "every socket's role")
        with pytest.raises(InvalidStatus):
            lab.console(lab.running)
    finally:
        for op in opened:
            op.close()
    wait_until(lambda: lab.ctx.loop.sockets_of_run(lab.running["id"]) == 0, "sockets closed")
    with pytest.raises(InvalidStatus):
        lab.console(lab.running, origin="http://evil.example")
    own = lab.console(lab.running, origin=lab.http_base)
    try:
        assert _role(own)["role"] == "controller"
    finally:
        own.close()


def _frame_with_presses(presses: list[int]) -> str:
    frame = json.loads(gamepad_frame(next(_seq), NEUTRAL))
    frame["presses"] = presses
    return json.dumps(frame)


def test_presses_counted_while_watching_never_fire_when_control_passes(lab: Lab) -> None:
    """A viewer tab's press counts run since its socket opened; the presses made while it only
    watched were never applied and must not all fire at once when it gains control."""
    controller = lab.ctx.loop.station.controller
    first = lab.console(lab.running)
    second = lab.console(lab.running)
    try:
        assert _role(first)["role"] == "controller"
        assert _role(second)["role"] == "viewer"
        watched = [0] * 17
        watched[BUTTON_LB] = 3  # three pad-pressure steps down, tapped on the watching tab
        second.ws.send(_frame_with_presses(watched))
        time.sleep(0.1)
        before_psi = controller.pressure_setpoint_psi
        second.ws.send(json.dumps({"type": "takeover"}))
        wait_until(lambda: second.controls[-1]["role"] == "controller", "the second's control")
        # The same totals again (no new press), then one real press: exactly one step.
        for _ in range(6):
            second.ws.send(_frame_with_presses(watched))
            time.sleep(1 / 60)
        assert controller.pressure_setpoint_psi == before_psi, "watched presses fired"
        pressed = list(watched)
        pressed[BUTTON_LB] += 1
        for _ in range(6):
            second.ws.send(_frame_with_presses(pressed))
            time.sleep(1 / 60)
        step_psi = lab.ctx.loop.station.mapping.pressure_step_psi
        wait_until(lambda: controller.pressure_setpoint_psi < before_psi, "the real press to apply")
        assert controller.pressure_setpoint_psi == pytest.approx(before_psi - step_psi)
    finally:
        first.close()
        second.close()
