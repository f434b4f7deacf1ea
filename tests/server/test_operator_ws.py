"""The operator WebSocket with a real client against the app served by uvicorn (CONTRACTS.md §4).

The server is the whole thing (``build_context``, the 100 Hz loop on its thread, recording on);
the client is the ``websockets`` library speaking to it over TCP, as the browser console does.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from server.app import create_app
from server.bench.clients import client_limits
from server.bench.loop import gamepad_frame, serve_in_thread
from server.context import ServerContext
from tests.server.api_fixtures import AUTH, server_context

pytestmark = pytest.mark.timeout(120)

FORWARD = [0.0, -1.0, 0.0, 0.0]
NEUTRAL = [0.0, 0.0, 0.0, 0.0]
_seq = itertools.count(1)


@dataclass
class Served:
    ctx: ServerContext
    app: Any
    api: httpx.Client
    ws_base: str
    run: dict[str, Any]

    def ws_url(self, token: str) -> str:
        return f"{self.ws_base}/ws/operator?token={token}"


@dataclass
class Operator:
    """A connected console: reads every message on a thread, sends snapshots when asked."""

    ws: ClientConnection
    states: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    others: list[dict[str, Any]] = field(default_factory=list)
    #: ``control`` messages (this socket's role), apart from replies to its frames.
    controls: list[dict[str, Any]] = field(default_factory=list)
    #: ``scene`` messages (the table and bin, on connect).
    scenes: list[dict[str, Any]] = field(default_factory=list)
    #: Every message's type, in order.
    order: list[str] = field(default_factory=list)
    last_seq: int = -1
    #: When the reader saw the socket close (monotonic s), None while it is open.
    closed_s: float | None = None

    def __post_init__(self) -> None:
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            for message in self.ws:
                data = json.loads(message)
                self.order.append(data["type"])
                if data["type"] == "state":
                    self.states.append((time.monotonic(), data))
                elif data["type"] == "control":
                    self.controls.append(data)
                elif data["type"] == "scene":
                    self.scenes.append(data)
                else:
                    self.others.append(data)
        except Exception:
            pass
        finally:
            self.closed_s = time.monotonic()

    def hold(self, axes: list[float], seconds: float, hz: float = 60.0) -> float:
        """Sends the same stick for ``seconds`` at ``hz``; returns when the last one went out."""
        end = time.monotonic() + seconds
        last = time.monotonic()
        while time.monotonic() < end:
            self.last_seq = next(_seq)
            self.ws.send(gamepad_frame(self.last_seq, axes))
            last = time.monotonic()
            time.sleep(1.0 / hz)
        return last

    def latest(self) -> dict[str, Any]:
        wait_until(lambda: bool(self.states), "a state message")
        return self.states[-1][1]

    def close(self) -> None:
        self.ws.close()
        self._thread.join(2.0)


def wait_until(predicate: Any, what: str, timeout_s: float = 2.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


@contextlib.contextmanager
def serve(data_dir: Path) -> Iterator[Served]:
    """A served server on SQLite in ``data_dir`` with a started human-condition run."""
    with server_context("sqlite", data_dir) as ctx:
        app = create_app(ctx.settings, context=ctx)
        with serve_in_thread(app) as base_url, httpx.Client(
            limits=client_limits(), base_url=base_url, headers=AUTH, timeout=30.0
        ) as api:  # fmt: skip
            study = api.post("/api/studies", json={"name": "ws"}).json()
            api.post(f"/api/studies/{study['id']}/participants", json={"code": "P01"})
            p2 = api.post(f"/api/studies/{study['id']}/participants", json={"code": "P02"}).json()
            assert p2["condition_order"][0] == "human"
            run = api.post(f"/api/participants/{p2['id']}/runs", json={"condition": "human"})
            assert run.status_code == 201, run.text
            started = api.post(f"/api/runs/{run.json()['id']}/start")
            assert started.status_code == 200, started.text
            assert started.json()["status"] == "running"
            yield Served(ctx, app, api, base_url.replace("http", "ws"), run.json())


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """Shared by the module's tests, which leave its run running."""
    with serve(Path(tmp_path_factory.mktemp("ws"))) as s:
        yield s


@pytest.fixture
def served_alone(tmp_path: Path) -> Iterator[Served]:
    """A server of the test's own, for a test that ends the run."""
    with serve(tmp_path) as s:
        yield s


@pytest.fixture
def operator(served: Served) -> Iterator[Operator]:
    op = Operator(connect(served.ws_url(served.run["operator_token"]), open_timeout=5))
    try:
        yield op
    finally:
        op.close()
        # The next test starts from an arm at rest, the e-stop released (a test that latched
        # it and failed before its own reset would leave it latched).
        wait_until(lambda: not any(served.ctx.loop.view.tick.record.a), "the arm to stop")
        served.api.post("/api/estop/reset").raise_for_status()


def test_an_invalid_token_is_refused(served: Served) -> None:
    for token in ("not-a-token", "", "x" * 500):
        with pytest.raises(InvalidStatus):
            connect(served.ws_url(token), open_timeout=5)
    # The app closes such a socket with 4401 before accepting it.
    client = TestClient(served.app)
    with (
        pytest.raises(WebSocketDisconnect) as refused,
        client.websocket_connect("/ws/operator?token=not-a-token"),
    ):
        pass
    assert refused.value.code == 4401


def test_the_socket_opens_with_the_stations_scene(served: Served, operator: Operator) -> None:
    operator.latest()
    assert operator.order[0] == "scene" and len(operator.scenes) == 1
    scene = operator.scenes[0]
    geometry = served.ctx.scene
    table = geometry.table
    assert scene["table"] == {
        "x_min_m": table.x_min, "x_max_m": table.x_max, "y_min_m": table.y_min,
        "y_max_m": table.y_max,
    }  # fmt: skip
    assert scene["bin"]["y_max_m"] == geometry.bin.y_max
    assert scene["placement"]["x_min_m"] == geometry.placement.x_min
    assert scene["table_z_m"] == geometry.table_z_m
    assert scene["bin_height_m"] == geometry.bin_height_m


def test_the_rest_scene_is_the_sockets_scene_and_needs_the_admin_token(
    served: Served, operator: Operator
) -> None:
    """The dashboard's setup sheet reads GET /api/scene: the same scene as the console's."""
    operator.latest()
    scene = served.api.get("/api/scene")
    assert scene.status_code == 200, scene.text
    assert scene.json() == operator.scenes[0]
    anonymous = httpx.get(f"{served.api.base_url}/api/scene")
    assert anonymous.status_code == 401


def test_a_stick_held_forward_moves_the_end_effector_forward(
    served: Served, operator: Operator
) -> None:
    start = operator.latest()
    assert start["run_status"] == "running" and start["mode"] == "human"
    n0 = len(operator.states)
    stats = served.ctx.loop.stats
    ticks0 = stats.ticks
    t0 = time.monotonic()
    operator.hold(FORWARD, 1.0)
    elapsed = time.monotonic() - t0
    wait_until(lambda: operator.latest()["seq"] == operator.last_seq, "the last input applied")
    end = operator.latest()
    dx, dy, dz = (e - s for e, s in zip(end["ee"], start["ee"], strict=True))
    assert dx > 0.05, (start["ee"], end["ee"])
    assert abs(dy) < 0.01 and abs(dz) < 0.01
    assert end["velocity"][0] > 0.05
    # State messages kept coming at the contract's rate or faster while the operator drove.
    rate_hz = (len(operator.states) - n0) / elapsed
    assert rate_hz >= 30.0, rate_hz
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(operator.states[n0:])]
    # No gap of the stream's own making: when the machine stalls the whole process (CI saw the
    # loop start a tick 433 ms late, which the loop reports as an overrun), every reader waits
    # alike, so a gap may exceed 0.2 s only by as much as the loop itself was late.
    # (The loop's lateness of each tick since the hold began, two ticks of slack either way.)
    during = tuple(stats.deviations_s)[-(stats.ticks - ticks0 + 2) :]
    loop_late_s = max([0.0, *during])
    assert max(gaps) < 0.2 + loop_late_s, (max(gaps), loop_late_s)


@pytest.mark.parametrize(
    "frame",
    [
        "not json",
        "[1, 2, 3]",
        json.dumps({"type": "gamepad", "seq": 1, "t_ms": 0.0, "axes": [0, -1], "buttons": []}),
        json.dumps(
            {
                "type": "gamepad",
                "seq": 1,
                "t_ms": 0.0,
                "axes": [0, -2.0, 0, 0],
                "buttons": [0.0] * 17,
            }
        ),
        json.dumps(
            {"type": "gamepad", "seq": "x", "t_ms": 0.0, "axes": FORWARD, "buttons": [0.0] * 17}
        ),
        json.dumps(
            {
                "type": "gamepad",
                "seq": 1,
                "t_ms": 0.0,
                "axes": FORWARD,
                "buttons": [0.0] * 17,
                "extra": 1,
            }
        ),
        json.dumps({"type": "teleport", "ee": [1, 1, 1]}),
        "x" * 5000,
    ],
    ids=["text", "array", "counts", "range", "seq", "extra", "type", "huge"],
)
def test_a_malformed_frame_gets_an_error_and_changes_nothing(
    operator: Operator, frame: str
) -> None:
    before = operator.latest()
    operator.ws.send(frame)
    wait_until(lambda: bool(operator.others), "the error reply")
    assert operator.others[0]["type"] == "error"
    assert isinstance(operator.others[0]["detail"], str) and operator.others[0]["detail"]
    time.sleep(0.3)
    after = operator.latest()
    assert after["seq"] == before["seq"]
    assert after["velocity"] == [0.0, 0.0, 0.0]
    assert after["ee"] == pytest.approx(before["ee"], abs=1e-3)
    assert after["estop"] is False


def test_each_console_is_told_only_of_its_own_frames_applied(served: Served) -> None:
    """Every console numbers its frames from 1, so the ``seq`` in its state is the last of its own
    frames the loop applied, -1 before any: the last participant's tab (which had sent more
    frames) or the tab that controls the run must not tell it that its input arrived.
    The REST state, for the experimenter, names the loop's last seq whoever sent it."""
    url = served.ws_url(served.run["operator_token"])
    state_url = f"/api/runs/{served.run['id']}/state"
    first = Operator(connect(url, open_timeout=5))
    try:
        wait_until(lambda: bool(first.controls), "the first tab's role")
        assert first.controls[0]["role"] == "controller"
        first.ws.send(gamepad_frame(5000, NEUTRAL))
        wait_until(lambda: first.latest()["seq"] == 5000, "the first tab's frame applied")
        viewer = Operator(connect(url, open_timeout=5))
        try:
            wait_until(lambda: len(viewer.states) >= 3, "the watching tab's states")
            assert {s["seq"] for _, s in viewer.states} == {-1}
        finally:
            viewer.close()
    finally:
        first.close()
    second = Operator(connect(url, open_timeout=5))
    try:
        wait_until(lambda: len(second.states) >= 3, "the next tab's states")
        assert {s["seq"] for _, s in second.states} == {-1}
        assert served.api.get(state_url).json()["seq"] == 5000
        second.ws.send(gamepad_frame(1, NEUTRAL))
        wait_until(lambda: second.latest()["seq"] == 1, "the next tab's own first frame applied")
        assert served.api.get(state_url).json()["seq"] == 1
    finally:
        second.close()


def test_the_arm_stops_within_250_ms_of_the_socket_closing(
    served: Served, operator: Operator
) -> None:
    last_input_s = operator.hold(FORWARD, 0.5)
    operator.ws.close()
    stopped_s = None
    while time.monotonic() - last_input_s < 1.0:
        state = served.api.get(f"/api/runs/{served.run['id']}/state").json()
        if state["velocity"] == [0.0, 0.0, 0.0]:
            stopped_s = time.monotonic()
            break
        time.sleep(0.005)
    assert stopped_s is not None, "the arm kept moving after the console went away"
    assert stopped_s - last_input_s <= 0.25
    assert max(s["velocity"][0] for _, s in operator.states[-20:]) > 0.05


def test_an_estop_frame_latches_the_estop(served: Served, operator: Operator) -> None:
    operator.ws.send(json.dumps({"type": "estop"}))
    wait_until(lambda: operator.latest()["estop"], "estop in the state")
    before = operator.latest()
    operator.hold(FORWARD, 0.3)
    time.sleep(0.1)
    after = operator.latest()
    assert after["estop"] is True
    assert after["velocity"] == [0.0, 0.0, 0.0]
    assert after["ee"] == pytest.approx(before["ee"], abs=1e-3)
    assert served.api.get("/api/loop").json()["estop"] is True
    # Latched: only an explicit reset clears it.
    assert served.api.post("/api/estop/reset").json() == {"estop": False}
    wait_until(lambda: not operator.latest()["estop"], "the estop reset")


def test_the_operator_token_expires_when_the_run_ends(served_alone: Served) -> None:
    # It ends the run: on the shared server, the tests after it could not connect (HTTP 403).
    served = served_alone
    finished = served.api.post(f"/api/runs/{served.run['id']}/finish")
    assert finished.status_code == 200, finished.text
    assert finished.json()["status"] == "finished"
    assert finished.json()["metrics"]["grasp_time_s"] is not None
    with pytest.raises(InvalidStatus):
        connect(served.ws_url(served.run["operator_token"]), open_timeout=5)


def test_reissuing_the_link_closes_the_old_links_open_socket_at_once(
    served_alone: Served,
) -> None:
    served = served_alone
    old = Operator(connect(served.ws_url(served.run["operator_token"]), open_timeout=5))
    viewer = Operator(connect(served.ws_url(served.run["operator_token"]), open_timeout=5))
    holding = threading.Event()
    holding.set()

    def keep_driving() -> None:
        # The old console keeps sending a forward stick at 60 Hz until its socket is gone.
        while holding.is_set() and old.closed_s is None:
            old.last_seq = next(_seq)
            with contextlib.suppress(Exception):
                old.ws.send(gamepad_frame(old.last_seq, FORWARD))
            time.sleep(1.0 / 60.0)

    driver = threading.Thread(target=keep_driving, daemon=True)
    driver.start()
    try:
        wait_until(lambda: old.latest()["velocity"][0] > 0.05, "the old link driving the arm")
        sent_s = time.monotonic()
        fresh = served.api.post(f"/api/runs/{served.run['id']}/operator-token")
        returned_s = time.monotonic()
        assert fresh.status_code == 200, fresh.text
        # When the request returns, the loop holds no input of the old link any more: its next
        # tick commands nothing, though the old socket was still sending.
        loop = served.ctx.loop

        def commanded() -> bool:
            tick = loop.view.tick
            return tick is not None and any(abs(v) > 1e-9 for v in tick.record.a)

        stopped_s = None
        while time.monotonic() - returned_s < 1.0:
            if not commanded():
                stopped_s = time.monotonic()
                break
            time.sleep(0.001)
        # Every socket of the old link is closed, with the code and reason the console shows.
        wait_until(lambda: old.closed_s is not None and viewer.closed_s is not None,
                   "the old link's sockets to close", timeout_s=1.0)  # fmt: skip
        for op in (old, viewer):
            assert op.ws.close_code == 4410, op.ws.close_code
            assert op.ws.close_reason == "this link was replaced"
        assert old.closed_s is not None and stopped_s is not None
        print(f"request {1e3 * (returned_s - sent_s):.1f} ms; socket closed "
              f"{1e3 * (old.closed_s - returned_s):+.1f} ms and the command was zero "
              f"{1e3 * (stopped_s - returned_s):+.1f} ms after it returned")  # fmt: skip
        # One tick is 10 ms; the bound leaves room for this VM's scheduling (tens of ms).
        assert old.closed_s - returned_s < 0.1
        assert stopped_s - returned_s < 0.1
        applied_seq = loop.view.seq
        time.sleep(0.3)
        # Nothing of the old link was applied since, and the arm came to rest.
        after = served.api.get(f"/api/runs/{served.run['id']}/state").json()
        assert after["seq"] == applied_seq and after["velocity"] == [0.0, 0.0, 0.0]
        # The old link is refused from now on; the new one opens.
        with pytest.raises(InvalidStatus):
            connect(served.ws_url(served.run["operator_token"]), open_timeout=5)
        new = Operator(connect(served.ws_url(fresh.json()["operator_token"]), open_timeout=5))
        try:
            assert new.latest()["run_status"] == "running"
        finally:
            new.close()
    finally:
        holding.clear()
        driver.join(2.0)
        old.close()
        viewer.close()
