"""The control loop on an injected clock: watchdog, overruns, input latency, failing ticks."""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from riso_control.backends.sim import SimBackend
from riso_control.controller import Controller
from riso_control.input_mapping import BUTTON_LB, BUTTON_RB, N_BUTTONS, GamepadSnapshot
from riso_control.scene import random_layout
from riso_control.sim.world import Simulator
from riso_control.station import Station
from server.context import idle_station
from server.db.engine import make_engine, make_session_factory, upgrade_to_head
from server.db.sample_writer import SampleWriter
from server.loop.control_loop import ControlLoop
from server.loop.recording import DbWorker, RunRecorder
from studies.protocol import load_protocol
from tests.server.helpers import add_study_tree

pytestmark = pytest.mark.timeout(60)

PERIOD_S = 0.01
TIMEOUT_S = 0.25
FORWARD = GamepadSnapshot((0.0, -1.0, 0.0, 0.0), (0.0,) * N_BUTTONS)


class FakeClock:
    """Monotonic time that only moves when told to (or when the loop sleeps)."""

    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s

    def sleep(self, dt_s: float) -> None:
        self.now_s += max(dt_s, 0.0)
        time.sleep(0)  # let other threads run, as a real sleep would


@dataclass
class LoopRig:
    loop: ControlLoop
    clock: FakeClock
    run_id: int
    writer: SampleWriter


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[LoopRig]:
    """A loop on the fake clock with a human-condition run loaded and recording."""
    engine = make_engine(f"sqlite:///{tmp_path / 'loop.sqlite3'}")
    upgrade_to_head(engine)
    sessions = make_session_factory(engine)
    with sessions.begin() as session:
        run_id = add_study_tree(session).runs[0].id
    writer, db = SampleWriter(engine), DbWorker(sessions)
    protocol = load_protocol("riso-2023")
    specs = protocol.catalog()
    backend = SimBackend(Simulator(specs, random_layout(specs, 3)))
    clock = FakeClock()
    loop = ControlLoop(
        # The idle station is replaced by the run's at load.
        idle_station(protocol),
        writer=writer,
        db=db,
        rate_hz=1.0 / PERIOD_S,
        input_timeout_s=TIMEOUT_S,
        clock=clock,
        sleep=clock.sleep,
    )
    loop.load(
        run_id,
        Station(
            backend,
            Controller(protocol.controller_config("human")),
            trial_timeout_s=protocol.trial_timeout_s,
        ),
    )
    loop.begin_recording(lambda t0_s: RunRecorder(run_id, writer, db, t0_s=t0_s))
    loop.set_console(connected=True, visible=True, gamepad=True)
    try:
        yield LoopRig(loop, clock, run_id, writer)
    finally:
        loop.stop()
        db.close()
        writer.close()
        engine.dispose()


def _tick(rig: LoopRig) -> Any:
    rig.clock.now_s += PERIOD_S
    return rig.loop.step(rig.clock())


def test_fresh_input_drives_and_stale_input_is_zeroed_by_the_watchdog(rig: LoopRig) -> None:
    rig.loop.submit_input(rig.run_id, FORWARD, seq=1)
    arrived_s = rig.clock()
    tick = _tick(rig)
    assert tick.record.a[0] > 0.1 and tick.record.input_active
    assert rig.loop.view.input_fresh and rig.loop.view.seq == 1
    # Still driving while the snapshot stays fresh through the tick's period...
    while rig.clock() + 2 * PERIOD_S - arrived_s <= TIMEOUT_S + 1e-9:
        tick = _tick(rig)
        assert tick.record.a[0] > 0.1
    # ...and stopped by the time the snapshot is TIMEOUT_S old, never later.
    tick = _tick(rig)
    assert TIMEOUT_S - PERIOD_S < rig.clock() - arrived_s <= TIMEOUT_S + 1e-9
    assert list(tick.record.a) == [0.0, 0.0, 0.0]
    assert not tick.record.input_active
    assert not rig.loop.view.input_fresh
    ee = tick.record.ee_m.copy()
    for _ in range(10):
        tick = _tick(rig)
    assert tick.record.ee_m == pytest.approx(ee, abs=1e-6)


def test_a_console_that_goes_away_stops_the_arm_at_the_next_tick(rig: LoopRig) -> None:
    rig.loop.submit_input(rig.run_id, FORWARD, seq=1)
    assert _tick(rig).record.a[0] > 0.1
    rig.loop.set_console(visible=False)
    assert list(_tick(rig).record.a) == [0.0, 0.0, 0.0]
    rig.loop.set_console(visible=True, connected=False)
    assert list(_tick(rig).record.a) == [0.0, 0.0, 0.0]


def test_input_for_another_run_is_ignored(rig: LoopRig) -> None:
    rig.loop.submit_input(rig.run_id + 1, FORWARD, seq=1)
    assert list(_tick(rig).record.a) == [0.0, 0.0, 0.0]


def test_input_latency_is_recorded_once_per_snapshot(rig: LoopRig) -> None:
    rig.clock.now_s += 0.003
    rig.loop.submit_input(rig.run_id, FORWARD, seq=7)
    rig.clock.now_s += 0.007
    rig.loop.step(rig.clock())
    _tick(rig)  # the same snapshot again: no second latency
    rig.clock.now_s += 0.002
    rig.loop.submit_input(rig.run_id, FORWARD, seq=8)
    rig.clock.now_s += 0.008
    rig.loop.step(rig.clock())
    assert list(rig.loop.stats.latencies_s) == pytest.approx([0.007, 0.008])
    assert rig.loop.view.seq == 8


def _run_until(rig: LoopRig, ticks: int) -> None:
    rig.loop.start()
    deadline = time.monotonic() + 20.0
    while rig.loop.stats.ticks < ticks:
        assert rig.loop.running, "the loop thread died"
        assert time.monotonic() < deadline, "the loop did not reach the tick count"
        time.sleep(0.001)
    rig.loop.stop()


def test_overruns_are_counted_and_missed_slots_skipped(rig: LoopRig) -> None:
    starts: list[float] = []
    step = rig.loop.step

    def slow_step(now: float) -> Any:
        starts.append(now)
        if len(starts) in (10, 20):
            # These ticks take 2.5 periods: the next tick starts 1.5 periods late.
            rig.clock.now_s += 2.5 * PERIOD_S
        return step(now)

    rig.loop.step = slow_step  # type: ignore[method-assign]
    _run_until(rig, 40)
    assert rig.loop.stats.overruns == 2
    deviations = list(rig.loop.stats.deviations_s)
    assert max(deviations) == pytest.approx(1.5 * PERIOD_S)
    assert sum(d > PERIOD_S for d in deviations) == 2
    # On time everywhere else (the fake clock wakes exactly when asked).
    assert sorted(deviations)[-3] == pytest.approx(0.0, abs=1e-9)
    # No burst of catch-up ticks after a late one: starts stay a period apart.
    gaps = [b - a for a, b in itertools.pairwise(starts)]
    assert min(gaps) == pytest.approx(PERIOD_S)


def test_a_tick_that_raises_does_not_stop_the_loop(rig: LoopRig) -> None:
    # The fault comes from the backend, as a driver's would (the compiled Station's methods
    # cannot be replaced on an instance).
    backend = rig.loop.station.backend
    read_state = backend.read_state
    calls = {"n": 0}

    def flaky_read_state() -> Any:
        calls["n"] += 1
        if calls["n"] == 5:
            raise RuntimeError("simulated driver fault")
        return read_state()

    backend.read_state = flaky_read_state  # type: ignore[method-assign]
    _run_until(rig, 30)
    assert calls["n"] >= 31  # it kept ticking after the fault
    # A failed tick holds the arm: the e-stop latches until someone resets it.
    assert rig.loop.station.controller.estop
    assert rig.loop.view.tick is not None and rig.loop.view.tick.record.estop
    rig.loop.submit_input(rig.run_id, FORWARD, seq=1)
    assert list(_tick(rig).record.a) == [0.0, 0.0, 0.0]


def test_samples_carry_the_measured_period_and_the_real_time_so_late_ticks_show(
    rig: LoopRig, tmp_path: Path
) -> None:
    """Ticks at 10 ms, then one 35 ms late: the stored loop_dt_s and t_s say so (issue 13 §5)."""
    import sqlalchemy as sa

    from server.db import models

    periods_s = [PERIOD_S] * 5 + [0.045] + [PERIOD_S] * 4
    for dt_s in periods_s:
        rig.clock.now_s += dt_s
        rig.loop.step(rig.clock())
    assert rig.writer.flush(5.0)
    with rig.writer._engine.connect() as connection:  # the writer's own database
        rows = connection.execute(
            sa.select(models.Sample.tick, models.Sample.t_s, models.Sample.loop_dt_s,
                      models.Sample.started_unix_s)
            .where(models.Sample.run_id == rig.run_id)
            .order_by(models.Sample.tick)
        ).all()  # fmt: skip
    assert [r.tick for r in rows] == list(range(len(periods_s)))
    # The first tick's period is nominal; every later one is what the clock measured.
    assert [round(r.loop_dt_s, 6) for r in rows[1:]] == [round(p, 6) for p in periods_s[1:]]
    # t_s is seconds since the run started on the real clock: the late tick is 45 ms after the
    # one before it, not 10 ms as a tick count would say.
    steps = [round(b.t_s - a.t_s, 6) for a, b in itertools.pairwise(rows)]
    assert steps == [round(p, 6) for p in periods_s[1:]]
    assert rows[0].t_s == 0.0
    assert all(r.started_unix_s is not None and r.started_unix_s > 1.7e9 for r in rows)


def _with_presses(totals: dict[int, int]) -> tuple[int, ...]:
    return tuple(totals.get(i, 0) for i in range(N_BUTTONS))


def test_presses_of_snapshots_replaced_before_a_tick_are_all_applied(rig: LoopRig) -> None:
    start_psi = _tick(rig).record.pressure_setpoint_psi
    neutral = GamepadSnapshot.neutral()
    first = rig.loop.open_console(rig.run_id)
    # Three LB taps, each in its own frame, all arriving between two ticks: only the last frame
    # is ever read, and its totals carry all three.
    for seq, total in enumerate((1, 2, 3), start=1):
        assert rig.loop.submit_input(
            rig.run_id, neutral, seq, first, press_totals=_with_presses({BUTTON_LB: total})
        )
    assert _tick(rig).record.pressure_setpoint_psi == pytest.approx(start_psi - 6.0)
    # The same totals again are no new press.
    rig.loop.submit_input(rig.run_id, neutral, 4, first, press_totals=_with_presses({BUTTON_LB: 3}))
    assert _tick(rig).record.pressure_setpoint_psi == pytest.approx(start_psi - 6.0)
    # A new socket counts from zero: its first press is one step, not a negative one.
    second = rig.loop.open_console(rig.run_id)
    rig.loop.close_console(first)
    assert rig.loop.submit_input(
        rig.run_id, neutral, 1, second, press_totals=_with_presses({BUTTON_LB: 1})
    )
    assert _tick(rig).record.pressure_setpoint_psi == pytest.approx(start_psi - 8.0)


def test_presses_while_the_console_is_hidden_never_fire_later(rig: LoopRig) -> None:
    start_psi = _tick(rig).record.pressure_setpoint_psi
    neutral = GamepadSnapshot.neutral()
    console = rig.loop.open_console(rig.run_id)
    rig.loop.set_socket_status(console, visible=False)
    rig.loop.submit_input(
        rig.run_id, neutral, 1, console, press_totals=_with_presses({BUTTON_RB: 2})
    )
    _tick(rig)
    rig.loop.set_socket_status(console, visible=True)
    rig.loop.submit_input(
        rig.run_id, neutral, 2, console, press_totals=_with_presses({BUTTON_RB: 2})
    )
    assert _tick(rig).record.pressure_setpoint_psi == pytest.approx(start_psi)


def test_presses_a_viewer_made_while_watching_never_fire_when_it_takes_over(
    rig: LoopRig,
) -> None:
    start_psi = _tick(rig).record.pressure_setpoint_psi
    neutral = GamepadSnapshot.neutral()
    rig.loop.open_console(rig.run_id)  # the first socket of the run controls it
    viewer = rig.loop.open_console(rig.run_id)
    # Three LB taps on the watching tab: refused, and spent.
    assert not rig.loop.submit_input(
        rig.run_id, neutral, 1, viewer, press_totals=_with_presses({BUTTON_LB: 3})
    )
    assert _tick(rig).record.pressure_setpoint_psi == pytest.approx(start_psi)
    rig.loop.takeover(viewer)
    assert rig.loop.submit_input(
        rig.run_id, neutral, 2, viewer, press_totals=_with_presses({BUTTON_LB: 3})
    )
    assert _tick(rig).record.pressure_setpoint_psi == pytest.approx(start_psi)
    # Its next tap, now in control, is one step.
    assert rig.loop.submit_input(
        rig.run_id, neutral, 3, viewer, press_totals=_with_presses({BUTTON_LB: 4})
    )
    assert _tick(rig).record.pressure_setpoint_psi == pytest.approx(start_psi - 2.0)


def test_presses_on_a_runs_tab_before_the_run_is_on_the_robot_never_fire_later(
    rig: LoopRig,
) -> None:
    neutral = GamepadSnapshot.neutral()
    next_run = rig.run_id + 1
    console = rig.loop.open_console(next_run)
    # The next participant's tab, open while another run is on the robot: two RB taps.
    assert not rig.loop.submit_input(
        next_run, neutral, 1, console, press_totals=_with_presses({BUTTON_RB: 2})
    )
    start_psi = _tick(rig).record.pressure_setpoint_psi
    # Its run goes on the robot (the same station, for the test) and the tab drives it.
    rig.loop.load(next_run, rig.loop.station, status="running")
    assert rig.loop.submit_input(
        next_run, neutral, 2, console, press_totals=_with_presses({BUTTON_RB: 2})
    )
    assert _tick(rig).record.pressure_setpoint_psi == pytest.approx(start_psi)
    assert rig.loop.submit_input(
        next_run, neutral, 3, console, press_totals=_with_presses({BUTTON_RB: 3})
    )
    assert _tick(rig).record.pressure_setpoint_psi == pytest.approx(start_psi + 2.0)


def test_overruns_are_summarised_at_most_once_a_minute(
    rig: LoopRig, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG, logger="server.loop.control_loop")
    for k in range(500):
        rig.loop._note_overrun(1000.0 + k * 0.05, 0.011 + (0.03 if k == 7 else 0.0))
    lines = [r.getMessage() for r in caplog.records if "overrun" in r.getMessage()]
    # 25 s of overruns: the first is reported at once, the rest wait for the minute.
    assert len(lines) == 1 and lines[0].startswith("control loop: 1 overrun(s)")
    rig.loop._note_overrun(1061.0, 0.012)
    lines = [r.getMessage() for r in caplog.records if "overrun" in r.getMessage()]
    assert len(lines) == 2
    assert "500 overrun(s)" in lines[1] and "worst 41.0 ms" in lines[1]


def test_the_cli_keeps_third_party_info_lines_quiet_unless_verbose() -> None:
    from server.cli import configure_logging

    try:
        configure_logging(verbose=False)
        assert not logging.getLogger("alembic.runtime.migration").isEnabledFor(logging.INFO)
        assert not logging.getLogger("httpx").isEnabledFor(logging.INFO)
        assert logging.getLogger("server.main").isEnabledFor(logging.INFO)
        configure_logging(verbose=True)
        assert logging.getLogger("httpx").isEnabledFor(logging.INFO)
    finally:
        for name in ("riso", "riso_control", "server", "studies", "alembic"):
            logging.getLogger(name).setLevel(logging.NOTSET)
        logging.getLogger().setLevel(logging.WARNING)
