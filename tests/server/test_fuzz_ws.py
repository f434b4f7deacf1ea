"""The operator WebSocket fuzzed with hypothesis (issue 8, item 3; CONTRACTS.md §4).

Hostile frames against the real socket of a started run, with the control loop running: random
JSON, frames that are almost a gamepad snapshot (a wrong type, NaN or Infinity, huge numbers, a
wrong-length array, an extra or a missing key), deep nesting, long strings, binary frames and
oversize frames. Each must get an ``error`` reply, leave the socket usable, and leave the loop's
applied input, e-stop, console status and end-effector exactly as they were. Then the limits: more
than 240 frames in a second get errors, frames over 4096 bytes get errors, whatever they hold.
"""

from __future__ import annotations

import collections
import json
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import hypothesis
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck
from hypothesis import strategies as st
from starlette.testclient import WebSocketTestSession

from server.api.routes.operator_ws import MAX_FRAME_BYTES, MAX_FRAMES_PER_S
from server.app import create_app
from server.context import ServerContext
from tests.server.api_fixtures import AUTH, server_context
from tests.server.fuzz_counts import record_counts

pytestmark = pytest.mark.timeout(180)

N_AXES, N_BUTTONS = 4, 17
MAX_EXAMPLES = 150
#: Long enough for the loop (100 Hz) to apply an input that was wrongly accepted.
SETTLE_S = 0.03

_counts: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)


@dataclass
class Served:
    ctx: ServerContext
    client: TestClient
    token: str
    run_id: int


@pytest.fixture(scope="module")
def served(
    tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest
) -> Iterator[Served]:
    """A server with a started human-condition run (whose socket the fuzzer speaks to)."""
    with server_context("sqlite", Path(tmp_path_factory.mktemp("ws-fuzz"))) as ctx:
        app = create_app(ctx.settings, context=ctx)
        with TestClient(app) as client:
            study = client.post("/api/studies", json={"name": "ws"}, headers=AUTH).json()
            for code in ("P01", "P02"):
                client.post(
                    f"/api/studies/{study['id']}/participants", json={"code": code}, headers=AUTH
                )
            run = client.post(
                "/api/participants/2/runs", json={"condition": "human"}, headers=AUTH
            ).json()
            started = client.post(f"/api/runs/{run['id']}/start", headers=AUTH)
            assert started.json()["status"] == "running", started.text
            yield Served(ctx, client, run["operator_token"], run["id"])
    record_counts(request.config, "ws", _counts)


@pytest.fixture
def socket(served: Served) -> Iterator[WebSocketTestSession]:
    with served.client.websocket_connect(f"/ws/operator?token={served.token}") as ws:
        yield ws
    # The next test starts with the e-stop released.
    served.ctx.loop.reset_estop("test")


# --- frames ----------------------------------------------------------------------------------
def gamepad(seq: int, axes: list[float] | None = None, **extra: Any) -> dict[str, Any]:
    return {
        "type": "gamepad",
        "seq": seq,
        "t_ms": 1.0,
        "axes": axes if axes is not None else [0.0] * N_AXES,
        "buttons": [0.0] * N_BUTTONS,
        **extra,
    }


def _number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _numbers_in(values: object, n: int, lo: float, hi: float) -> bool:
    return (
        isinstance(values, list)
        and len(values) == n
        and all(_number(v) and lo <= v <= hi for v in values)  # type: ignore[operator]
    )


def is_valid(data: object) -> bool:
    """CONTRACTS.md §4 written out independently of the server's schemas."""
    if not isinstance(data, dict):
        return False
    kind = data.get("type")
    if kind == "gamepad":
        seq = data.get("seq")
        return (
            set(data) == {"type", "seq", "t_ms", "axes", "buttons"}
            and isinstance(seq, int)
            and not isinstance(seq, bool)
            and 0 <= seq <= 2**53
            and _number(data["t_ms"])
            and _numbers_in(data["axes"], N_AXES, -1.0, 1.0)
            and _numbers_in(data["buttons"], N_BUTTONS, 0.0, 1.0)
        )
    if kind in ("estop", "status", "ping"):
        return (
            set(data) <= {"type", "visible", "gamepad_connected", "t_ms"}
            and all(
                data.get(k) is None or isinstance(data[k], bool)
                for k in ("visible", "gamepad_connected")
            )
            and (data.get("t_ms") is None or _number(data["t_ms"]))
        )
    return False


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats()
    | st.text(max_size=40),
    lambda inner: (
        st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=12), inner, max_size=6)
    ),
    max_leaves=25,
)
wrong_values = st.one_of(
    json_values,
    st.sampled_from(
        [math.nan, math.inf, -math.inf, 1e308, 2**64, -1, 2**53 + 1, "1", "0.5", True, [], {}]
    ),
)
KEYS = ("type", "seq", "t_ms", "axes", "buttons")


@st.composite
def almost_gamepad(draw: st.DrawFn) -> dict[str, Any]:
    """A valid snapshot with one or two things broken (a frame the console might get wrong)."""
    frame = gamepad(draw(st.integers(1, 10_000)), [0.0, -1.0, 0.0, 0.0])
    for _ in range(draw(st.integers(1, 2))):
        how = draw(st.sampled_from(["value", "item", "length", "extra", "missing", "type"]))
        key = draw(st.sampled_from(KEYS))
        if how == "value":
            frame[key] = draw(wrong_values)
        elif how == "item" and isinstance(frame.get(key), list) and frame[key]:
            i = draw(st.integers(0, len(frame[key]) - 1))
            frame[key][i] = draw(wrong_values)
        elif how == "length":
            n = draw(st.sampled_from([0, 1, 3, 5, 16, 18, 100]))
            frame[key if key in ("axes", "buttons") else "axes"] = [0.0] * n
        elif how == "extra":
            frame[draw(st.text(min_size=1, max_size=12))] = draw(json_values)
        elif how == "missing":
            frame.pop(key, None)
        else:
            frame["type"] = draw(
                st.sampled_from(["Gamepad", "gamepad ", "teleport", "estop", "status", ""])
                | st.text(max_size=10)
            )
    return frame


@st.composite
def almost_control(draw: st.DrawFn) -> dict[str, Any]:
    """A control frame with a wrong type or an extra key (e.g. a malformed e-stop)."""
    frame: dict[str, Any] = {"type": draw(st.sampled_from(["estop", "status", "ping"]))}
    key = draw(st.sampled_from(["visible", "gamepad_connected", "t_ms", "extra", "seq"]))
    frame[key] = draw(wrong_values)
    return frame


def _as_text(value: object) -> str:
    # Python writes NaN and Infinity as the bare literals a hostile client would send.
    return json.dumps(value)


hostile_text = st.one_of(
    json_values.map(_as_text),
    almost_gamepad().map(_as_text),
    almost_control().map(_as_text),
    st.text(max_size=200),
    st.integers(1, 3000).map(lambda depth: "[" * depth + "]" * depth),
    st.integers(1, 3000).map(lambda depth: '{"a":' * depth + "1" + "}" * depth),
    st.sampled_from(
        ["", "{", "NaN", "Infinity", "-Infinity", "1e999", "9" * 4000, '"' + "x" * 4000 + '"']
    ),
)


# --- the loop's state ------------------------------------------------------------------------
def snapshot(ctx: ServerContext) -> dict[str, Any]:
    """What a frame could change: the input applied, the e-stop, the console, the end-effector."""
    loop = ctx.loop
    view = loop.view
    ee = view.tick.record.ee_m if view.tick is not None else None
    return {
        "seq": view.seq,
        "estop": loop.station.controller.estop,
        "console": (loop.console.visible, loop.console.gamepad_connected, loop.console.connected),
        # Each socket's own state and who controls each run (issue 13).
        "sockets": loop.console_states(),
        "ee": None if ee is None else [float(v) for v in ee],
    }


def assert_unchanged(before: dict[str, Any], after: dict[str, Any], what: str) -> None:
    assert after["seq"] == before["seq"], what
    assert after["estop"] == before["estop"], what
    assert after["console"] == before["console"], what
    assert after["sockets"] == before["sockets"], what
    if before["ee"] is not None:
        assert after["ee"] == pytest.approx(before["ee"], abs=1e-6), what


def next_reply(ws: WebSocketTestSession, timeout_s: float = 2.0) -> dict[str, Any] | None:
    """The next message that is not a ``state`` (states arrive at 50 Hz, so this never hangs)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        message = json.loads(ws.receive_text())
        # ``control`` says the socket's role (on connect, on change) and ``scene`` the table (on
        # connect): neither is a reply to a frame.
        if message.get("type") not in ("state", "control", "scene"):
            return message  # type: ignore[no-any-return]
    return None


def settle(ws: WebSocketTestSession) -> None:
    """Drain state messages for a few loop ticks."""
    end = time.monotonic() + SETTLE_S
    while time.monotonic() < end:
        message = json.loads(ws.receive_text())
        assert message["type"] in ("state", "control", "scene"), message


def prime(served: Served, ws: WebSocketTestSession, seq: int) -> None:
    """A valid neutral snapshot, applied: the baseline the hostile frames must not move."""
    ws.send_text(json.dumps(gamepad(seq)))
    deadline = time.monotonic() + 2.0
    while served.ctx.loop.view.seq != seq:
        assert time.monotonic() < deadline, "the valid snapshot was never applied"
        ws.receive_text()


def expect_error(served: Served, ws: WebSocketTestSession, send: Any, kind: str) -> None:
    counts = _counts[kind]
    counts["tried"] += 1
    before = snapshot(served.ctx)
    send()
    reply = next_reply(ws)
    assert reply is not None, f"no reply to a hostile {kind} frame"
    assert reply["type"] == "error", reply
    assert isinstance(reply["detail"], str) and reply["detail"]
    counts["error_reply"] += 1
    settle(ws)
    assert_unchanged(before, snapshot(served.ctx), kind)


# --- tests -----------------------------------------------------------------------------------
def test_the_oracle_agrees_with_the_contract() -> None:
    assert is_valid(gamepad(1))
    assert is_valid({"type": "status", "visible": False})
    assert not is_valid(gamepad(1, extra=1))
    assert not is_valid(gamepad(True))
    assert not is_valid({"type": "ping", "t_ms": math.nan})


@hypothesis.settings(
    max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
    suppress_health_check=list(HealthCheck),
)  # fmt: skip
@hypothesis.given(text=hostile_text)
# Numbers as strings, floats for an int, booleans for numbers: each once moved the arm (pydantic's
# lax mode coerced them), so each is always tried.
@hypothesis.example(text=json.dumps(gamepad("7")))  # type: ignore[arg-type]
@hypothesis.example(text=json.dumps(gamepad(7.0)))  # type: ignore[arg-type]
@hypothesis.example(text=json.dumps(gamepad(7, ["0", "-1", "0", "0"])))  # type: ignore[list-item]
@hypothesis.example(text=json.dumps(gamepad(7, [False, True, False, False])))
@hypothesis.example(text=json.dumps({"type": "status", "visible": "no"}))
@hypothesis.example(text=json.dumps({"type": "status", "gamepad_connected": 0}))
@hypothesis.example(text='{"type": "ping", "t_ms": NaN}')
def test_a_hostile_text_frame_gets_an_error_and_changes_nothing(
    served: Served, socket: WebSocketTestSession, text: str
) -> None:
    try:
        valid = is_valid(json.loads(text))
    except (ValueError, RecursionError):
        valid = False
    if len(text.encode()) > MAX_FRAME_BYTES:
        kind = "oversize text"
    elif valid:
        hypothesis.reject()
    else:
        kind = "hostile text"
    if served.ctx.loop.view.seq < 0:
        prime(served, socket, 1)
    expect_error(served, socket, lambda: socket.send_text(text), kind)


@hypothesis.settings(
    max_examples=40, deadline=None, derandomize=True, database=None,
    suppress_health_check=list(HealthCheck),
)  # fmt: skip
@hypothesis.given(data=st.binary(max_size=300) | st.just(json.dumps(gamepad(99)).encode()))
def test_a_binary_frame_gets_an_error_and_changes_nothing(
    served: Served, socket: WebSocketTestSession, data: bytes
) -> None:
    # Even a valid snapshot sent as a binary frame is refused: the contract is JSON text frames.
    expect_error(served, socket, lambda: socket.send_bytes(data), "binary")


def test_the_socket_stays_usable_after_hostile_frames(
    served: Served, socket: WebSocketTestSession
) -> None:
    for frame in ("not json", "[" * 2000, "\x00", json.dumps(gamepad(-1))):
        socket.send_text(frame)
        assert next_reply(socket) is not None
    socket.send_bytes(b"\xff" * 10)
    assert next_reply(socket) is not None
    socket.send_text(json.dumps({"type": "ping", "t_ms": 12.5}))
    assert next_reply(socket) == {"type": "pong", "t_ms": 12.5}
    seq = served.ctx.loop.view.seq + 1000
    prime(served, socket, seq)
    assert served.ctx.loop.view.seq == seq


def test_a_malformed_estop_does_not_latch_and_a_valid_one_does(
    served: Served, socket: WebSocketTestSession
) -> None:
    for frame in (
        {"type": "estop", "extra": 1},
        {"type": "estop", "visible": "yes"},
        {"type": "Estop"},
        {"type": ["estop"]},
    ):
        expect_error(served, socket, lambda f=frame: socket.send_text(json.dumps(f)), "estop")
    assert served.ctx.loop.station.controller.estop is False
    socket.send_text(json.dumps({"type": "estop"}))
    deadline = time.monotonic() + 2.0
    while not served.ctx.loop.station.controller.estop:
        assert time.monotonic() < deadline
        socket.receive_text()


def test_frames_over_the_size_limit_are_refused_whatever_they_hold(
    served: Served, socket: WebSocketTestSession
) -> None:
    prime(served, socket, served.ctx.loop.view.seq + 1)
    seq = served.ctx.loop.view.seq + 1
    valid = json.dumps(gamepad(seq))
    # A valid snapshot padded with JSON whitespace to exactly the limit is accepted...
    at_limit = valid + " " * (MAX_FRAME_BYTES - len(valid))
    assert len(at_limit.encode()) == MAX_FRAME_BYTES
    # ... one byte more is not, nor is the limit in characters but not in bytes (é is 2 bytes),
    # nor a megabyte.
    over = [
        at_limit + " ",
        json.dumps(gamepad(seq, note="é" * 3000), ensure_ascii=False),
        valid + " " * 2**20,
    ]
    for frame in over:
        expect_error(served, socket, lambda f=frame: socket.send_text(f), "oversize text")
    socket.send_text(at_limit)
    deadline = time.monotonic() + 2.0
    while served.ctx.loop.view.seq != seq:
        assert time.monotonic() < deadline, "a frame at the size limit was refused"
        reply = json.loads(socket.receive_text())
        assert reply["type"] in ("state", "control", "scene"), reply


def test_more_than_240_frames_in_a_second_get_errors(
    served: Served, socket: WebSocketTestSession
) -> None:
    # Twice the limit and more in a burst: however the burst straddles the server's one-second
    # windows, at least the excess over two windows is refused.
    n = 2 * MAX_FRAMES_PER_S + 60
    base = served.ctx.loop.view.seq + 1
    start = time.monotonic()
    for i in range(n):
        socket.send_text(json.dumps(gamepad(base + i)))
    sent_s = time.monotonic() - start
    time.sleep(1.1)
    socket.send_text(json.dumps({"type": "ping", "t_ms": 1.0}))
    errors = 0
    while (reply := next_reply(socket)) is not None and reply["type"] != "pong":
        assert reply["type"] == "error" and "rate limit" in reply["detail"], reply
        errors += 1
    _counts["rate limit burst"].update(tried=n, error_reply=errors)
    assert sent_s < 1.0, "the burst was too slow to test the limit"
    assert errors >= n - 2 * MAX_FRAMES_PER_S, errors
    # After the window the socket takes input again.
    seq = base + n + 1
    prime(served, socket, seq)


def test_an_estop_beyond_the_rate_limit_still_latches(
    served: Served, socket: WebSocketTestSession
) -> None:
    base = served.ctx.loop.view.seq + 1
    for i in range(2 * MAX_FRAMES_PER_S + 10):
        socket.send_text(json.dumps(gamepad(base + i)))
    socket.send_text(json.dumps({"type": "estop"}))
    deadline = time.monotonic() + 3.0
    while not served.ctx.loop.station.controller.estop:
        assert time.monotonic() < deadline, "an e-stop over the rate limit was dropped"
        socket.receive_text()
    _counts["estop over the rate limit"].update(tried=1)
