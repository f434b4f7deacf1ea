"""The pad pressure driver against the firmware emulator on a pseudo-terminal."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from riso_control.drivers.base import DeviceError, DeviceNotConnected
from riso_control.drivers.firmware_emulator import FirmwareEmulator, FrameParser
from riso_control.drivers.pressure_serial import (
    CalibrationError,
    PressureCalibration,
    SerialPressureRegulator,
)

pytest.importorskip("serial", reason="pyserial missing: pip install 'riso[serial]'")
pytestmark = [pytest.mark.serial_emulator, pytest.mark.timeout(30)]

# A rig-like table: full vacuum at 0 V, atmospheric at 6 V, +2.9 psi at 10 V, kinked at 0 psi.
CAL = PressureCalibration(
    psi=(-13.0, -6.0, 0.0, 2.9), volts=(0.0, 3.0, 6.0, 10.0), safe_min_psi=-12.0, safe_max_psi=2.0
)


class FakeClock:
    def __init__(self) -> None:
        self.t_s = 100.0

    def __call__(self) -> float:
        return self.t_s


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[FirmwareEmulator]:
    with FirmwareEmulator(tmp_path / "ttyPAD") as emu:
        yield emu


def test_frames_reach_the_firmware_with_the_calibrated_volts(emulator: FirmwareEmulator) -> None:
    with SerialPressureRegulator(emulator.port, CAL) as reg:
        assert emulator.wait_for_frames(1)
        assert emulator.last_volts == pytest.approx(6.0)  # connects at 0 psi
        time.sleep(reg.min_interval_s)
        assert reg.set_pressure_psi(-9.5) == -9.5
        assert emulator.wait_for_frames(2)
        # Halfway between -13 psi (0 V) and -6 psi (3 V).
        assert emulator.last_volts == pytest.approx(1.5, abs=0.005)
        assert reg.commanded_psi == -9.5


def test_garbage_on_the_line_is_ignored(emulator: FirmwareEmulator) -> None:
    fd = os.open(emulator.port, os.O_WRONLY | os.O_NOCTTY)
    try:
        os.write(fd, b"noise<2.5>\xff\x00<abc><nan><11.0><1e1><3.0<4.25>>>junk<<7.5>")
        os.write(fd, b"<" + b"1" * 40 + b">")
    finally:
        os.close(fd)
    assert emulator.wait_for_frames(3)
    time.sleep(0.05)
    assert [f.volts for f in emulator.frames] == [2.5, 4.25, 7.5]
    assert emulator.rejected_frames >= 6


def test_parser_keeps_state_across_reads() -> None:
    p = FrameParser()
    assert p.feed(b"<3.") == []
    assert p.feed(b"25>") == [3.25]


def test_calibration_interpolates_clamps_and_inverts() -> None:
    assert CAL.volts_for(-13.0) == pytest.approx(CAL.volts_for(-12.0))  # clamped to the safe min
    assert CAL.volts_for(-12.0) == pytest.approx(3.0 / 7.0)
    assert CAL.volts_for(50.0) == pytest.approx(6.0 + 4.0 * 2.0 / 2.9)
    assert CAL.clamp_psi(-40.0) == -12.0
    for psi in (-12.0, -7.3, 0.0, 1.1, 2.0):
        assert CAL.psi_for(CAL.volts_for(psi)) == pytest.approx(psi)
    inverted = PressureCalibration((-13.0, 0.0), (10.0, 2.0), -13.0, 0.0)
    assert inverted.volts_for(-6.5) == pytest.approx(6.0)
    assert inverted.psi_for(6.0) == pytest.approx(-6.5)


@pytest.mark.parametrize(
    ("psi", "volts", "lo", "hi", "why"),
    [
        ((-13.0, 0.0, -1.0), (0.0, 6.0, 8.0), -13.0, -1.0, "increasing"),
        ((-13.0, -6.0, 0.0), (0.0, 5.0, 4.0), -13.0, 0.0, "monotonic"),
        ((-13.0, 0.0), (0.0, 12.0), -13.0, 0.0, "0.0–10.0 V"),
        ((-13.0, 0.0), (0.0, 6.0), -14.0, 0.0, "inside the calibrated range"),
        ((-13.0,), (0.0,), -13.0, -13.0, "two points"),
    ],
)
def test_bad_calibrations_are_refused(
    psi: tuple[float, ...], volts: tuple[float, ...], lo: float, hi: float, why: str
) -> None:
    with pytest.raises(CalibrationError, match=why):
        PressureCalibration(psi, volts, lo, hi)


def test_writes_are_rate_limited_and_kept_alive(emulator: FirmwareEmulator) -> None:
    clock = FakeClock()
    reg = SerialPressureRegulator(
        emulator.port, CAL, max_rate_hz=50.0, keepalive_s=0.5, clock=clock
    )
    reg.connect()
    assert emulator.wait_for_frames(1)
    # 100 setpoint changes within 10 ms of robot-loop time: only the first frame goes out now.
    for i in range(100):
        clock.t_s += 0.0001
        reg.set_pressure_psi(-0.1 * i)
    assert reg.frames_sent == 1
    # The latest setpoint goes out once 1/50 s has passed since the last frame.
    clock.t_s += 0.02
    reg.poll()
    assert emulator.wait_for_frames(2)
    assert emulator.last_volts == pytest.approx(CAL.volts_for(-9.9), abs=0.005)
    # Unchanged setpoint: silence until the keep-alive is due.
    for _ in range(40):
        clock.t_s += 0.01
        reg.poll()
    assert reg.frames_sent == 2
    clock.t_s += 0.1
    reg.poll()
    assert reg.frames_sent == 3
    assert emulator.wait_for_frames(3)
    reg.close()


def test_vanished_device_is_reconnected_and_gets_the_setpoint(
    emulator: FirmwareEmulator,
) -> None:
    reg = SerialPressureRegulator(emulator.port, CAL, reconnect_interval_s=0.02)
    reg.connect()
    assert emulator.wait_for_frames(1)
    emulator.vanish()
    deadline = time.monotonic() + 2.0
    while reg.connected and time.monotonic() < deadline:
        time.sleep(0.025)
        reg.set_pressure_psi(-4.0)
    assert not reg.connected
    # The setpoint is still reported as what was commanded, not as what reached the board.
    assert reg.commanded_psi == -4.0
    emulator.reappear()
    before = len(emulator.frames)
    deadline = time.monotonic() + 2.0
    while not reg.connected and time.monotonic() < deadline:
        time.sleep(0.025)
        reg.poll()
    assert reg.connected and reg.reconnects == 1
    assert emulator.wait_for_frames(before + 1)
    assert emulator.last_volts == pytest.approx(CAL.volts_for(-4.0), abs=0.005)
    reg.close()


def test_missing_port_is_a_clear_error(tmp_path: Path) -> None:
    reg = SerialPressureRegulator(str(tmp_path / "nothing"), CAL)
    with pytest.raises(DeviceError, match="cannot open"):
        reg.connect()
    with pytest.raises(DeviceNotConnected):
        reg.set_pressure_psi(0.0)


def test_a_second_driver_on_the_same_port_is_refused_and_the_first_keeps_it(
    emulator: FirmwareEmulator,
) -> None:
    """A second server started on this rig by mistake (another station name, so no station
    lock stops it) must not command the pads too: its open fails, the first goes on."""
    with SerialPressureRegulator(emulator.port, CAL) as first:
        assert emulator.wait_for_frames(1)
        second = SerialPressureRegulator(emulator.port, CAL)
        with pytest.raises(DeviceError, match=r"cannot open .*lock"):
            second.connect()
        assert not second.connected
        time.sleep(first.min_interval_s)
        first.set_pressure_psi(-9.5)
        assert emulator.wait_for_frames(2)
        assert emulator.last_volts == pytest.approx(1.5, abs=0.005)
    # Closed, the port is free again.
    with SerialPressureRegulator(emulator.port, CAL) as again:
        assert again.connected
