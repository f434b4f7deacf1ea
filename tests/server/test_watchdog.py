"""The watchdog stops the arm: the commanded velocity is zero within 250 ms of the last input.

Issue 8 asks to show it in the simulator and against franky-sim. In the simulator the real control
loop runs on its own thread at 100 Hz on the wall clock, and every command is logged as it goes
out to the backend. Against franky-sim the rig backend (Franka arm and hand on franky-sim, the
pad regulator on the firmware emulator) is ticked through the same loop, whose clock is the
robot's own (franky-sim runs slower than real time, so only the robot's clock is meaningful).
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from riso_control.backends.base import Backend
from riso_control.backends.sim import SimBackend
from riso_control.controller import Controller
from riso_control.input_mapping import N_BUTTONS, GamepadSnapshot
from riso_control.records import RobotCommand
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

log = logging.getLogger(__name__)

PERIOD_S = 0.01
TIMEOUT_S = 0.25
#: What a real thread on a shared machine adds to the watchdog's own bound (the timeout plus one
#: period): the sleep's overshoot and the tick's work before its command goes out.
JITTER_S = 0.005
FORWARD = GamepadSnapshot((0.0, -1.0, 0.0, 0.0), (0.0,) * N_BUTTONS)
INPUT_HZ = 60.0


@dataclass(frozen=True)
class Sent:
    """One command as it reached the backend: the loop's clock [s] and ‖dq‖ [rad/s]."""

    t_s: float
    dq_norm_radps: float


@dataclass
class CommandLog:
    """Wraps a backend's ``send`` to log every command at the moment it goes out."""

    clock: Callable[[], float]
    sent: list[Sent] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def wrap(self, backend: Backend) -> None:
        send = backend.send

        def logged(command: RobotCommand) -> None:
            send(command)
            entry = Sent(self.clock(), float(np.linalg.norm(command.dq_radps)))
            with self._lock:
                self.sent.append(entry)

        backend.send = logged  # type: ignore[method-assign]

    def snapshot(self) -> list[Sent]:
        with self._lock:
            return list(self.sent)


def first_stop_after(sent: list[Sent], t_s: float) -> Sent:
    """The first zero command after ``t_s``; asserts that every later command is zero too."""
    after = [s for s in sent if s.t_s > t_s]
    stops = [i for i, s in enumerate(after) if s.dq_norm_radps == 0.0]
    assert stops, f"the arm was still commanded to move {after[-1].t_s - t_s:.3f} s later"
    first = stops[0]
    moving = [s for s in after[first:] if s.dq_norm_radps != 0.0]
    assert not moving, f"moving again {moving[0].t_s - t_s:.3f} s after, once stopped"
    return after[first]


# --- the simulator, real thread, wall clock ------------------------------------------------------
@dataclass
class RunningLoop:
    loop: ControlLoop
    run_id: int
    commands: CommandLog
    _seq: Iterator[int] = field(default_factory=lambda: itertools.count(1))

    def drive(self, seconds: float) -> float:
        """Submits the stick held forward at 60 Hz for ``seconds``.

        Returns:
            The loop clock just before the last snapshot was submitted (at most its arrival).
        """
        end_s = self.loop.clock() + seconds
        while True:
            before_s = self.loop.clock()
            self.loop.submit_input(self.run_id, FORWARD, next(self._seq))
            if before_s >= end_s:
                return before_s
            time.sleep(1.0 / INPUT_HZ)


@pytest.fixture
def running(tmp_path: Path) -> Iterator[RunningLoop]:
    """The server's loop on its thread at 100 Hz, a human-condition run loaded and recording."""
    engine = make_engine(f"sqlite:///{tmp_path / 'watchdog.sqlite3'}")
    upgrade_to_head(engine)
    sessions = make_session_factory(engine)
    with sessions.begin() as session:
        run_id = add_study_tree(session).runs[0].id
    writer, db = SampleWriter(engine), DbWorker(sessions)
    protocol = load_protocol("riso-2023")
    specs = protocol.catalog()
    backend = SimBackend(Simulator(specs, random_layout(specs, 3)))
    loop = ControlLoop(
        idle_station(protocol),
        writer=writer,
        db=db,
        rate_hz=1.0 / PERIOD_S,
        input_timeout_s=TIMEOUT_S,
    )
    commands = CommandLog(loop.clock)
    commands.wrap(backend)
    station = Station(backend, Controller(protocol.controller_config("human")))
    loop.load(run_id, station)
    loop.begin_recording(lambda t0_s: RunRecorder(run_id, writer, db, t0_s=t0_s))
    loop.set_console(connected=True, visible=True, gamepad=True)
    loop.start()
    try:
        yield RunningLoop(loop, run_id, commands)
    finally:
        loop.stop()
        db.close()
        writer.close()
        engine.dispose()


@pytest.mark.timeout(30)
def test_the_arm_stops_within_250_ms_of_the_last_input(running: RunningLoop) -> None:
    last_input_s = running.drive(1.0)
    time.sleep(TIMEOUT_S + 0.25)
    sent = running.commands.snapshot()
    driving = [s for s in sent if s.t_s <= last_input_s]
    # The stick moved the arm on (nearly) every tick while the operator held it.
    assert len(driving) > 80
    assert sum(s.dq_norm_radps > 0.01 for s in driving) > 0.9 * len(driving)
    stop = first_stop_after(sent, last_input_s)
    latency_s = stop.t_s - last_input_s
    log.warning("simulator: zero command %.1f ms after the last input", latency_s * 1e3)
    # It kept driving while the input was fresh, and the zero command went out no later than
    # the timeout after the last input (up to the thread's scheduling jitter).
    assert TIMEOUT_S - 2 * PERIOD_S < latency_s <= TIMEOUT_S + JITTER_S, latency_s


@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    ("what", "console"),
    [
        ("console hidden", {"visible": False}),
        ("gamepad disconnected", {"gamepad": False}),
        ("socket closed", {"connected": False}),
    ],
)
def test_a_console_that_goes_away_stops_the_arm_at_the_next_tick(
    running: RunningLoop, what: str, console: dict[str, bool]
) -> None:
    running.drive(0.6)
    went_away_s = running.loop.clock()
    running.loop.set_console(**console)
    if what != "socket closed":
        # Fresh snapshots keep coming (the tab is hidden, not gone): they must not drive.
        running.drive(0.4)
    time.sleep(0.3)
    sent = running.commands.snapshot()
    assert any(s.dq_norm_radps > 0.01 for s in sent if s.t_s <= went_away_s)
    stop = first_stop_after(sent, went_away_s)
    latency_s = stop.t_s - went_away_s
    log.warning("simulator, %s: zero command %.1f ms after", what, latency_s * 1e3)
    assert latency_s <= PERIOD_S + JITTER_S, latency_s


# --- franky-sim, the robot's clock ---------------------------------------------------------------
#: The rig's pad calibration (rig.example.toml): 0 psi is 6 V.
PAD_CALIBRATION = {
    "psi": (-13.0, -9.0, -4.5, 0.0, 1.5, 2.9),
    "volts": (0.00, 1.85, 3.95, 6.00, 7.95, 10.00),
    "safe_min_psi": -13.0,
    "safe_max_psi": 2.9,
}
#: ‖dq‖ below this is an arm that has stopped [rad/s]: under 2 % of the ~1.3 rad/s the stick
#: drives from franky-sim's start pose. After the stop the simulated joints settle with a small
#: decaying tail (~0.015 rad/s, gone within about 0.4 s) that this does not count as motion.
AT_REST_RADPS = 0.02
#: How long the arm may take to brake once commanded to stop, on its own clock [s].
BRAKING_S = 0.1


@dataclass(frozen=True)
class RobotTick:
    """One tick against franky-sim, on the robot's clock [s]."""

    t_s: float
    command_norm_radps: float
    measured_norm_radps: float
    ee_x_m: float


@pytest.mark.franky_sim
@pytest.mark.serial_emulator
@pytest.mark.timeout(120)
def test_the_rig_stops_within_250_ms_of_the_last_input_on_the_robot_clock(
    franky_sim: str, tmp_path: Path
) -> None:
    pytest.importorskip("serial", reason="pyserial missing: pip install 'riso[serial]'")
    from riso_control.backends.rig import RigBackend, planned_views
    from riso_control.drivers.firmware_emulator import FirmwareEmulator
    from riso_control.drivers.franka import FrankaArm, FrankaHand
    from riso_control.drivers.pressure_serial import PressureCalibration, SerialPressureRegulator

    protocol = load_protocol("riso-2023")
    specs = protocol.catalog()
    engine = make_engine(f"sqlite:///{tmp_path / 'rig.sqlite3'}")
    sessions = make_session_factory(engine)
    writer, db = SampleWriter(engine), DbWorker(sessions)
    calibration = PressureCalibration(**PAD_CALIBRATION)  # type: ignore[arg-type]
    with (
        FirmwareEmulator(tmp_path / "ttyPAD") as emulator,
        FrankaArm(franky_sim, relative_dynamics_factor=0.1, realtime=False) as arm,
        FrankaHand(franky_sim) as hand,
        SerialPressureRegulator(emulator.port, calibration) as pressure,
    ):
        backend = RigBackend(arm, hand, pressure, specs)
        backend.reset_for_run(planned_views(specs, random_layout(specs, 3)))
        station = Station(backend, Controller(protocol.controller_config("human")))

        def robot_clock() -> float:
            return arm.read_state().t_s

        # The loop's watchdog and its ticks on the robot's clock: 250 ms means 250 ms of robot
        # time, however much slower than real time franky-sim runs on this machine.
        loop = ControlLoop(
            station, writer=writer, db=db, rate_hz=1.0 / PERIOD_S, input_timeout_s=TIMEOUT_S,
            clock=robot_clock,
        )  # fmt: skip
        loop.load(1, station, status="running")
        loop.set_console(connected=True, visible=True, gamepad=True)
        t0_s = robot_clock()
        input_until_s, observe_until_s = t0_s + 1.0, t0_s + 1.7
        next_tick_s = next_input_s = t0_s
        last_input_s = t0_s
        seq = itertools.count(1)
        ticks: list[RobotTick] = []
        wall_deadline = time.monotonic() + 60.0
        while True:
            now_s = robot_clock()
            if now_s < next_tick_s:
                assert time.monotonic() < wall_deadline, "franky-sim's clock stopped"
                time.sleep(0.0005)
                continue
            if now_s >= observe_until_s:
                break
            if now_s < input_until_s and now_s >= next_input_s:
                last_input_s = robot_clock()
                loop.submit_input(1, FORWARD, next(seq))
                next_input_s += 1.0 / INPUT_HZ
            tick = loop.step(now_s)
            state = station.state
            ticks.append(
                RobotTick(
                    now_s,
                    float(np.linalg.norm(tick.command.dq_radps)),
                    float(np.linalg.norm(state.dq_radps)),
                    float(tick.record.ee_m[0]),
                )
            )
            next_tick_s = max(next_tick_s + PERIOD_S, now_s)
        wall_s = time.monotonic() - (wall_deadline - 60.0)

    writer.close()
    db.close()
    engine.dispose()
    driving = [t for t in ticks if t.t_s <= last_input_s]
    # The real (simulated) arm drove forward under the stick.
    assert max(t.measured_norm_radps for t in driving) > 0.05
    assert driving[-1].ee_x_m - driving[0].ee_x_m > 0.01
    sent = [Sent(t.t_s, t.command_norm_radps) for t in ticks]
    stop = first_stop_after(sent, last_input_s)
    command_latency_s = stop.t_s - last_input_s
    after = [t for t in ticks if t.t_s > last_input_s]
    moving = [i for i, t in enumerate(after) if t.measured_norm_radps >= AT_REST_RADPS]
    assert len(moving) < len(after), "the arm never came to rest"
    at_rest = after[moving[-1] + 1] if moving else after[0]
    rest_latency_s = at_rest.t_s - last_input_s
    log.warning(
        "franky-sim (%.2f× real time): zero command %.1f ms, arm at rest %.1f ms after the last "
        "input, robot clock",
        (ticks[-1].t_s - ticks[0].t_s) / wall_s,
        command_latency_s * 1e3,
        rest_latency_s * 1e3,
    )
    assert TIMEOUT_S - 2 * PERIOD_S < command_latency_s <= TIMEOUT_S + JITTER_S, command_latency_s
    # Commanded to stop, the arm brakes to rest, and stays there (every later tick is at rest).
    assert rest_latency_s <= command_latency_s + BRAKING_S, rest_latency_s
    assert after[-1].measured_norm_radps < 0.1 * AT_REST_RADPS
