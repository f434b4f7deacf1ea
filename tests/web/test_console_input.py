"""The console's input clock in headless Chromium, with a 3D view that starves the drawing.

The issue's failure: the pad was polled once per drawn frame, so with the 3D view rendered in
software (SwiftShader) the server got 0.6-2.6 frames/s, taps were lost and a held trigger gave a
quarter of its force. Here the embedded view is a WebGL page that renders as hard as SwiftShader
lets it (the page draws about 1 frame/s), framed from its own origin as the viewer is; the
console must still send at its nominal rate and lose no press.

Measured while writing this: with the same view framed from the console's own origin (one
renderer process), even a 4 ms timer ran under 2 times/s, because the view's WebGL calls block
the shared main thread; from another origin, with the console's ``Origin-Agent-Cluster`` header,
the timer ran 140-190 times/s. No script can poll a pad on a blocked thread: the view must stay on
its own origin.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from typing import Any

import pytest
import sqlalchemy as sa

from server.bench.console import STRESS_VIEWER, controlled_gamepad_script, stress_viewer_url
from server.db import models
from server.db.packing import unpack_f32
from tests.web.conftest import LiveServer

pytestmark = pytest.mark.browser

#: The console's nominal send rate (web/console.js SEND_HZ).
SEND_HZ = 60.0
#: The server's mapping (riso_control/input_mapping.py InputMapping defaults).
PRESSURE_STEP_PSI = 2.0
FORCE_RATE_NPS = 40.0
#: The end of each window compared with the console's own 2 s rate estimate [s] (its figure
#: is drawn once a second here, so it covers about the 3 s before it is read).
RECENT_S = 3.0

#: The scripted pad, with the console's own drawing held to 1 frame/s (the issue's rate with
#: the software-rendered view): any input that waited for a frame would arrive at 1 frame/s.
CONTROLLED_GAMEPAD = controlled_gamepad_script(slow_frames=True)

#: A page script logging the console's socket traffic: each input frame as it left
#: (``[seq, t_ms, button values...]``, ``window.__sentFrames``) and, for each state message,
#: when it arrived and the last input seq the server's loop had applied (``window.__acks``).
FRAME_LOG = """
(() => {
  window.__sentFrames = []; window.__acks = [];
  const Native = window.WebSocket;
  window.WebSocket = class extends Native {
    constructor(...args) {
      super(...args);
      this.addEventListener("message", (e) => {
        let m;
        try { m = JSON.parse(e.data); } catch { return; }
        if (m.type !== "state" || !Number.isInteger(m.seq)) return;
        window.__acks.push([performance.now(), m.seq]);
      });
    }
    send(data) {
      let m = {};
      try { m = JSON.parse(data); } catch {}
      if (m.type === "gamepad") window.__sentFrames.push([m.seq, m.t_ms, ...m.buttons]);
      return super.send(data);
    }
  };
})();
"""


@pytest.fixture
def run(live_server: LiveServer) -> Iterator[dict[str, Any]]:
    created = live_server.new_run(name="input clock")
    yield created
    live_server.api.post("/api/estop/reset")
    status = live_server.api.get(f"/api/runs/{created['id']}").json()["status"]
    if status == "running":
        live_server.finish(created["id"])


def _open_with_view(page: Any, live_server: LiveServer, run: dict[str, Any]) -> None:
    """The console with the stress view embedded and the controlled pad, its run started."""
    viewer_url = stress_viewer_url(live_server.base_url)
    page.route(
        viewer_url,
        lambda route: route.fulfill(status=200, content_type="text/html", body=STRESS_VIEWER),
    )
    page.add_init_script(CONTROLLED_GAMEPAD)
    # Not "load": that waits for the view's first frame, which is the slow part on purpose.
    page.goto(
        f"{live_server.base_url}/console?token={run['operator_token']}&viewer={viewer_url}",
        wait_until="domcontentloaded",
    )
    page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
    assert page.locator("#viewer").is_visible(), "the embedded 3D view must be on"
    live_server.api.post(f"/api/runs/{run['id']}/start").raise_for_status()
    wait_state(live_server, run, lambda s: s["run_status"] == "running")


def state(live_server: LiveServer, run: dict[str, Any]) -> dict[str, Any]:
    return dict(live_server.api.get(f"/api/runs/{run['id']}/state").json())


def wait_state(
    live_server: LiveServer, run: dict[str, Any], ok: Any, timeout_s: float = 10.0
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        s = state(live_server, run)
        if ok(s):
            return s
        if time.monotonic() > deadline:
            raise AssertionError(f"state never matched: {s}")
        time.sleep(0.05)


def settled_pressure_psi(
    live_server: LiveServer, run: dict[str, Any], expected_psi: float
) -> float:
    """The pressure setpoint once it has stepped down to ``expected_psi`` (or 5 s passed), read
    0.5 s later so that a step too many shows too. Waiting for the steps rather than a fixed
    time: a loaded host can deliver the last tap late."""
    deadline = time.monotonic() + 5.0
    while (
        state(live_server, run)["pressure_setpoint_psi"] > expected_psi + 1e-6
        and time.monotonic() < deadline
    ):
        time.sleep(0.05)
    time.sleep(0.5)
    return float(state(live_server, run)["pressure_setpoint_psi"])


def test_a_held_stick_reaches_the_server_on_its_own_clock_while_the_view_renders(
    page: Any, live_server: LiveServer, run: dict[str, Any]
) -> None:
    """Input on its own clock: the server gets tens of frames per drawn frame, and the console
    tells the operator the rate it really sends.

    The nominal 60 frames/s is what a quiet machine gives (59-61 here, the README's figure);
    that is a figure for a benchmark, not an assertion, because other processes on a 2-core
    machine decide it (one CI run gave 35-37 frames/s in every window while the loop itself
    ran late). What no load explains is the issue's failure, input waiting for drawing: 0.6-2.6
    frames/s with the page drawing about as often. So the floor is a third of the nominal rate
    (a frame every 50 ms, five per watchdog timeout) and ten frames per drawn frame.
    """
    _open_with_view(page, live_server, run)
    start_x_m = state(live_server, run)["ee"][0]
    page.evaluate("window.__pad.axes[1] = -1")
    time.sleep(0.5)
    loop = live_server.ctx.loop
    floor_hz = SEND_HZ / 3
    # Up to three windows, the best counts: a window in which other processes starved the whole
    # machine says nothing about rendering; input tied to drawing fails every window.
    windows: list[str] = []
    best: tuple[float, float, float, dict[str, Any]] | None = None
    for _ in range(3):
        frames0, draws0, t0 = loop.input_frames, page.evaluate("window.__frames"), time.monotonic()
        time.sleep(4.0 - RECENT_S)
        frames_recent, t_recent = loop.input_frames, time.monotonic()
        time.sleep(RECENT_S)
        frames1, draws1, t1 = loop.input_frames, page.evaluate("window.__frames"), time.monotonic()
        shown = page.evaluate(
            """() => ({hz: Number(document.getElementById('send-rate').dataset.hz),
                       warning: document.getElementById('input-warn').textContent})"""
        )
        rate_hz = (frames1 - frames0) / (t1 - t0)
        recent_hz = (frames1 - frames_recent) / (t1 - t_recent)
        draw_hz = (draws1 - draws0) / (t1 - t0)
        windows.append(f"{rate_hz:.1f} frames/s (page drew {draw_hz:.1f}/s)")
        print(f"server received {windows[-1]}; the console showed {shown['hz']:.1f}/s")
        if best is None or rate_hz > best[0]:
            best = (rate_hz, draw_hz, recent_hz, shown)
        if rate_hz >= 0.95 * SEND_HZ:
            break
    assert best is not None
    rate_hz, draw_hz, recent_hz, shown = best
    assert rate_hz >= floor_hz and rate_hz >= 10 * max(draw_hz, 0.1), "; ".join(windows)
    # The console's own 2 s estimate (drawn at its last frame, up to 1 s before it is read here)
    # agrees with what the server received over the window's last RECENT_S, and it warns
    # exactly when that rate is below its threshold (web/console.js RATE_WARN_FRACTION).
    assert shown["hz"] == pytest.approx(recent_hz, rel=0.3), (shown, recent_hz, windows)
    says_slow = "input sent at" in shown["warning"]
    assert says_slow == (shown["hz"] < 0.9 * SEND_HZ), shown
    # Forward by distance, not by the speed at the end: after three windows (12 s, a loaded
    # machine) the arm has reached the workspace's front edge and stands there.
    moved = state(live_server, run)
    assert moved["ee"][0] - start_x_m > 0.05, (start_x_m, moved["ee"])


def test_three_80ms_bumper_taps_are_three_pressure_steps(
    page: Any, live_server: LiveServer, run: dict[str, Any]
) -> None:
    _open_with_view(page, live_server, run)
    before = wait_state(live_server, run, lambda s: s["pressure_setpoint_psi"] is not None)
    start_psi = before["pressure_setpoint_psi"]
    # LB steps the pressure down (toward grip); taps of 80 ms, 150 ms apart, timed by the page.
    page.evaluate(
        """() => new Promise((done) => {
        let n = 0;
        const tap = () => {
          window.__press(4, 1);
          setTimeout(() => {
            window.__press(4, 0);
            n += 1;
            if (n < 3) setTimeout(tap, 150); else done();
          }, 80);
        };
        tap();
    })"""
    )
    expected_psi = start_psi - 3 * PRESSURE_STEP_PSI
    after = settled_pressure_psi(live_server, run, expected_psi)
    assert after == pytest.approx(expected_psi, abs=1e-6), (start_psi, after)


def test_keyboard_taps_shorter_than_a_send_period_each_count(
    page: Any, live_server: LiveServer, run: dict[str, Any]
) -> None:
    viewer_url = stress_viewer_url(live_server.base_url)
    page.route(
        viewer_url,
        lambda route: route.fulfill(status=200, content_type="text/html", body=STRESS_VIEWER),
    )
    page.goto(
        f"{live_server.base_url}/console?token={run['operator_token']}&viewer={viewer_url}",
        wait_until="domcontentloaded",
    )
    page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
    live_server.api.post(f"/api/runs/{run['id']}/start").raise_for_status()
    start_psi = wait_state(live_server, run, lambda s: s["run_status"] == "running")[
        "pressure_setpoint_psi"
    ]
    # Three Q presses (LB), each released within the same millisecond: no snapshot ever shows
    # the key down, only the latched press counts.
    page.evaluate(
        """() => { for (let i = 0; i < 3; i++) {
        document.dispatchEvent(new KeyboardEvent('keydown', {code: 'KeyQ'}));
        document.dispatchEvent(new KeyboardEvent('keyup', {code: 'KeyQ'}));
    } }"""
    )
    expected_psi = start_psi - 3 * PRESSURE_STEP_PSI
    after = settled_pressure_psi(live_server, run, expected_psi)
    assert after == pytest.approx(expected_psi, abs=1e-6), (start_psi, after)


def _recorded_ticks(live_server: LiveServer, run_id: int) -> list[Any]:
    """The run's stored samples, in tick order: tick, t_s, measured period, force, buttons."""
    table = models.Sample.__table__
    with live_server.ctx.sessions() as session:
        return list(
            session.execute(
                sa.select(table.c.tick, table.c.t_s, table.c.loop_dt_s, table.c.force_n,
                          table.c.buttons)
                .where(table.c.run_id == run_id)
                .order_by(table.c.tick)
            ).all()
        )  # fmt: skip


def test_holding_a_trigger_one_second_changes_the_force_by_the_documented_rate(
    page: Any, live_server: LiveServer, run: dict[str, Any]
) -> None:
    """Checked on the recorded ticks, so that a loaded machine cannot fake a pass or a failure.

    The claim has two parts. The console's part: the server saw the trigger held, tick after
    tick with no gap, for as long as the page held it (input tied to drawing saw it for a frame
    or two: +11 N for a 1 s hold). The server's part: each held tick adds the documented rate
    times the loop's real period, bounded at five periods (server/loop/control_loop.py), so a
    held trigger is time, not frames. On a quiet machine the two give 40 N per second held; on
    a starved one (CI once ran the loop at 75 % of its ticks) they still hold exactly.
    """
    page.add_init_script(FRAME_LOG)
    _open_with_view(page, live_server, run)
    before = state(live_server, run)["force_n"]
    # RT raises the force; from high up, LT lowers it, so the clamp never cuts the change short.
    # (The setpoint is clamped to 0..70 N: riso_control/safety.py.)
    button, sign = (7, 1.0) if before <= 70.0 - 44.0 else (6, -1.0)
    assert sign > 0 or before >= 44.0, f"no room for a 40 N change from {before} N"
    # The hold as the page really timed it (a loaded machine fires a 1 s timer late).
    pressed_ms, released_ms = page.evaluate(
        f"""() => new Promise((done) => {{
        window.__press({button}, 1);
        const t0 = performance.now();
        setTimeout(() => {{ window.__press({button}, 0); done([t0, performance.now()]); }}, 1000);
    }})"""
    )
    time.sleep(0.5)
    live_server.finish(run["id"])  # the run's samples are all stored once it has finished
    sent, acks = page.evaluate("[window.__sentFrames, window.__acks]")

    # The console's part, on the page: the first frame to carry the press and the first to carry
    # the release went out within one send gap of the page's own press and release.
    press = next(f for f in sent if f[1] >= pressed_ms and f[2 + button] >= 0.5)
    release = next(f for f in sent if f[1] >= released_ms and f[2 + button] < 0.5)
    during = [f for f in sent if press[0] <= f[0] < release[0]]
    assert all(f[2 + button] >= 0.5 for f in during), "the page sent the hold with gaps"
    times_ms = [f[1] for f in sent]
    gap_ms = max(b - a for a, b in itertools.pairwise(times_ms))
    assert press[1] - pressed_ms <= gap_ms and release[1] - released_ms <= gap_ms
    # Input tied to drawing (1 frame/s here) sends one or two frames in a 1 s hold.
    held_ms = released_ms - pressed_ms
    assert len(during) >= 0.25 * SEND_HZ * held_ms / 1000.0, (
        f"the page sent {len(during)} frames over a {held_ms:.0f} ms hold"
    )

    ticks = _recorded_ticks(live_server, run["id"])
    held = [i for i, r in enumerate(ticks) if unpack_f32(r.buttons)[button] >= 0.5]
    assert held, "the server never saw the trigger held"
    first, last = held[0], held[-1]
    # A tick inside the hold without the trigger is a tick whose input had gone stale: no frame
    # for the watchdog's 250 ms, so the loop held the arm and the grip (a starved machine: one CI
    # run lost 1 tick of 88 so). Input tied to drawing leaves most of the hold stale: at its
    # 0.6-2.6 frames/s each frame keeps at most 24 ticks fresh, so at most 62 of 100 are held.
    span = last - first + 1
    assert len(held) >= 0.8 * span, (
        f"the server saw the trigger on {len(held)} of the hold's {span} ticks"
    )
    period_s = live_server.ctx.loop.period_s
    held_s = ticks[last + 1].t_s - ticks[first].t_s
    worst_dt_s = max(r.loop_dt_s for r in ticks[first : last + 2])

    # The server's part of the timing: it held the trigger from the tick that applied the press
    # frame to the one that applied the release, so its hold is the page's sent one plus the
    # release's delivery minus the press's. Each delivery (socket, event loop, the loop's next
    # tick) is at least 0 and at most the time until the page saw the frame applied (the state
    # stream names the last of this socket's frames the loop applied; before it did, an earlier
    # test's console made this bound negative): a fixed tolerance flaked both ways on a loaded
    # machine (the server saw 797 and 1150 ms of 1003 ms holds).
    def delivery_bound_s(frame: list[float]) -> float:
        acked_ms = next(t for t, seq in acks if seq >= frame[0])
        assert acked_ms >= frame[1], f"seq {frame[0]} acknowledged before it was sent"
        return (acked_ms - frame[1]) / 1000.0

    sent_hold_s = (release[1] - press[1]) / 1000.0
    low_s = sent_hold_s - delivery_bound_s(press) - worst_dt_s
    high_s = sent_hold_s + delivery_bound_s(release) + worst_dt_s
    assert low_s <= held_s <= high_s, (
        f"the server saw a {held_s * 1e3:.0f} ms hold; the page sent {sent_hold_s * 1e3:.0f} ms "
        f"(bounds from the frames' delivery: {low_s * 1e3:.0f}-{high_s * 1e3:.0f} ms)"
    )
    # Only held ticks change the force: a stale tick holds it.
    expected_n = sum(FORCE_RATE_NPS * min(max(ticks[i].loop_dt_s, 0.0), 5 * period_s) for i in held)
    change_n = (ticks[last].force_n - ticks[first - 1].force_n) * sign
    assert change_n == pytest.approx(expected_n, abs=1e-3), (
        f"force changed {change_n:.2f} N over {len(held)} held ticks (expected {expected_n:.2f})"
    )
    print(
        f"held {held_ms:.0f} ms, sent {sent_hold_s * 1e3:.0f} ms over {len(during)} frames; the "
        f"server saw {held_s * 1e3:.0f} ms ({low_s * 1e3:.0f}-{high_s * 1e3:.0f}) over "
        f"{len(held)} ticks; "
        f"force {change_n:+.1f} N (the documented rate over the hold: "
        f"{FORCE_RATE_NPS * held_ms / 1000:.1f} N)"
    )


def _tap_q(page: Any, times: int) -> None:
    page.evaluate(
        """(n) => { for (let i = 0; i < n; i++) {
        document.dispatchEvent(new KeyboardEvent('keydown', {code: 'KeyQ'}));
        document.dispatchEvent(new KeyboardEvent('keyup', {code: 'KeyQ'}));
    } }""",
        times,
    )


def test_a_watching_tab_says_so_and_its_taps_never_fire_when_it_takes_over(
    page: Any, live_server: LiveServer, run: dict[str, Any]
) -> None:
    page.goto(f"{live_server.base_url}/console?token={run['operator_token']}")
    page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
    live_server.api.post(f"/api/runs/{run['id']}/start").raise_for_status()
    start_psi = wait_state(live_server, run, lambda s: s["run_status"] == "running")[
        "pressure_setpoint_psi"
    ]
    second = page.context.new_page()
    try:
        second.goto(f"{live_server.base_url}/console?token={run['operator_token']}")
        second.wait_for_function("document.getElementById('conn').textContent.includes('viewer')")
        # It sends nothing that drives the arm, so it shows no send rate of its own.
        second.wait_for_function("document.getElementById('send-rate').textContent === 'watching'")
        _tap_q(second, 3)
        time.sleep(0.3)
        second.locator("#conn").click()  # take over
        second.wait_for_function("document.getElementById('conn').textContent === 'connected'")
        page.wait_for_function("document.getElementById('conn').textContent.includes('viewer')")
        second.wait_for_function(
            "/^\\d+\\/60 Hz$/.test(document.getElementById('send-rate').textContent)"
        )
        # The three taps made while watching never reach the pads...
        now_psi = wait_state(live_server, run, lambda s: s["pressure_setpoint_psi"] is not None)[
            "pressure_setpoint_psi"
        ]
        assert now_psi == pytest.approx(start_psi, abs=1e-6)
        # ...and a tap once in control is one step.
        _tap_q(second, 1)
        expected_psi = start_psi - PRESSURE_STEP_PSI
        after = settled_pressure_psi(live_server, run, expected_psi)
        assert after == pytest.approx(expected_psi, abs=1e-6), (start_psi, after)
    finally:
        second.close()
