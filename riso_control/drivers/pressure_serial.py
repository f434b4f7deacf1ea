"""The pads' pressure regulator: an Arduino that takes ``<V>`` frames over USB serial.

The lab's firmware reads ASCII frames ``<V>`` (V in volts, 0–10, e.g. ``<3.25>``) at 115200 baud,
writes V to a DAC driving the electronic regulator's analog input, and answers nothing. So this
driver is open loop: ``commanded_psi`` is what it asked for, never a measurement.

The psi ↔ volts relation is the rig's own (regulator model, supply, DAC offset), measured once
with a gauge and stored in ``rig.toml`` as a table that ``PressureCalibration`` interpolates.

pyserial is imported in ``connect()``; the ``serial`` extra installs it.
"""

from __future__ import annotations

import bisect
import itertools
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from riso_control.drivers.base import (
    DeviceError,
    DeviceNotConnected,
    PressureRegulator,
    import_sdk,
)

log = logging.getLogger(__name__)

BAUD_RATE = 115200
VOLTS_MIN = 0.0
VOLTS_MAX = 10.0


class CalibrationError(ValueError):
    """A psi ↔ volts table is not usable: too short, not monotonic, or out of the DAC's range."""


@dataclass(frozen=True)
class PressureCalibration:
    """Piecewise-linear psi ↔ volts map, clamped to a safe pressure range.

    Args:
        psi: pressures [psi] at the table's points, strictly increasing.
        volts: the DAC volts giving each pressure, strictly monotonic (either direction: some
            regulators are wired so that more volts means more vacuum), each in 0–10 V.
        safe_min_psi, safe_max_psi: the commanded range; setpoints outside it are clamped to it.
            Must lie inside the table (no extrapolation beyond what was measured).
    """

    psi: tuple[float, ...]
    volts: tuple[float, ...]
    safe_min_psi: float
    safe_max_psi: float

    def __post_init__(self) -> None:
        p, v = self.psi, self.volts
        if len(p) != len(v):
            raise CalibrationError("psi and volts must have the same number of points")
        if len(p) < 2:
            raise CalibrationError("the calibration needs at least two points")
        if not all(math.isfinite(x) for x in (*p, *v, self.safe_min_psi, self.safe_max_psi)):
            raise CalibrationError("calibration values must be finite numbers")
        if any(b <= a for a, b in itertools.pairwise(p)):
            raise CalibrationError("psi points must be strictly increasing")
        dv = [b - a for a, b in itertools.pairwise(v)]
        if not (all(d > 0 for d in dv) or all(d < 0 for d in dv)):
            raise CalibrationError("volts must be strictly monotonic in psi (one direction)")
        if any(not VOLTS_MIN <= x <= VOLTS_MAX for x in v):
            raise CalibrationError(f"volts must be within {VOLTS_MIN}–{VOLTS_MAX} V (the DAC)")
        if not self.safe_min_psi < self.safe_max_psi:
            raise CalibrationError("safe_min_psi must be below safe_max_psi")
        if self.safe_min_psi < p[0] or self.safe_max_psi > p[-1]:
            raise CalibrationError(
                f"the safe range {self.safe_min_psi}…{self.safe_max_psi} psi must lie inside the "
                f"calibrated range {p[0]}…{p[-1]} psi"
            )

    def clamp_psi(self, pressure_psi: float) -> float:
        """The setpoint limited to the safe range [psi]."""
        return min(max(pressure_psi, self.safe_min_psi), self.safe_max_psi)

    def volts_for(self, pressure_psi: float) -> float:
        """DAC volts for a pressure [psi], after clamping to the safe range."""
        return _interp(self.clamp_psi(pressure_psi), self.psi, self.volts)

    def psi_for(self, volts: float) -> float:
        """The pressure [psi] the table gives for some volts (inverse map, clamped to the table)."""
        if self.volts[0] < self.volts[-1]:
            return _interp(volts, self.volts, self.psi)
        return _interp(volts, self.volts[::-1], self.psi[::-1])


def _interp(x: float, xs: Sequence[float], ys: Sequence[float]) -> float:
    """Linear interpolation in increasing ``xs``, clamped at both ends."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = bisect.bisect_right(xs, x) - 1
    frac = (x - xs[i]) / (xs[i + 1] - xs[i])
    return ys[i] + frac * (ys[i + 1] - ys[i])


def encode_frame(volts: float) -> bytes:
    """The firmware's frame for some volts, two decimals (the DAC's 12 bits are ≈ 2.4 mV)."""
    if not (math.isfinite(volts) and VOLTS_MIN <= volts <= VOLTS_MAX):
        raise ValueError(f"volts must be within {VOLTS_MIN}–{VOLTS_MAX}, got {volts}")
    return f"<{volts:.2f}>".encode("ascii")


class SerialPort(Protocol):
    """What the driver uses of ``serial.Serial``."""

    def write(self, data: bytes) -> int | None: ...

    def flush(self) -> None: ...

    def close(self) -> None: ...


class SerialPressureRegulator(PressureRegulator):
    """The Arduino regulator behind the ``PressureRegulator`` protocol.

    Writes are rate limited: a new setpoint goes out at once unless the last frame was sent less
    than ``1 / max_rate_hz`` ago, in which case it waits for the next ``poll()`` (the latest
    setpoint wins; intermediate ones are dropped, which is what a regulator with a 0.1 s response
    would make of them anyway). An unchanged setpoint is re-sent every ``keepalive_s`` so that a
    board that was reset (the Arduino reboots when the port is re-opened) gets it back.

    When a write fails (the board was unplugged) the driver closes the port and retries opening
    it every ``reconnect_interval_s`` from ``poll()``/``set_pressure_psi``; on success it re-sends
    the current setpoint.

    Args:
        port: the serial device (``/dev/serial/by-id/usb-Arduino...`` survives re-plugging;
            ``/dev/ttyACM0`` may not).
        calibration: the rig's psi ↔ volts table and safe range.
        baud: the firmware's baud rate.
        max_rate_hz: upper bound on frames per second.
        keepalive_s: re-send period of an unchanged setpoint.
        reconnect_interval_s: how often to try re-opening a vanished port.
        initial_psi: the setpoint sent on connect (atmospheric, 0 psi: pads neither grip nor push).
        clock: monotonic time source [s], injectable for tests.
        open_port: opens the port; defaults to ``serial.Serial`` (imported on ``connect``).
    """

    def __init__(
        self,
        port: str,
        calibration: PressureCalibration,
        *,
        baud: int = BAUD_RATE,
        max_rate_hz: float = 50.0,
        keepalive_s: float = 0.5,
        reconnect_interval_s: float = 0.5,
        initial_psi: float = 0.0,
        clock: Callable[[], float] = time.monotonic,
        open_port: Callable[[str, int], SerialPort] | None = None,
        name: str | None = None,
    ) -> None:
        if max_rate_hz <= 0.0 or keepalive_s <= 0.0 or reconnect_interval_s <= 0.0:
            raise ValueError("max_rate_hz, keepalive_s and reconnect_interval_s must be > 0")
        self.name = name or f"pad pressure regulator on {port}"
        self.port = port
        self.calibration = calibration
        self.baud = baud
        self.min_interval_s = 1.0 / max_rate_hz
        self.keepalive_s = keepalive_s
        self.reconnect_interval_s = reconnect_interval_s
        self._clock = clock
        self._open_port = open_port
        self._serial: SerialPort | None = None
        self._serial_errors: tuple[type[BaseException], ...] = (OSError,)
        self._wanted = False
        self._commanded_psi = calibration.clamp_psi(initial_psi)
        self._sent_volts: float | None = None
        self._sent_psi: float | None = None
        self._last_write_s = -math.inf
        self._next_reconnect_s = -math.inf
        self.frames_sent = 0
        self.reconnects = 0

    # --- connection ----------------------------------------------------------------------------
    def connect(self) -> None:
        """Open the port and send the current setpoint.

        Raises:
            DeviceMissingSDK: pyserial is not installed.
            DeviceError: the port cannot be opened (the message has the OS's reason).
        """
        if self._open_port is None:
            serial: Any = import_sdk(
                "serial", device="the pad pressure regulator", package="pyserial", extra="serial"
            )
            self._serial_errors = (OSError, serial.SerialException)

            def open_serial(port: str, baud: int) -> SerialPort:
                # write_timeout bounds a write to a wedged USB device so it never stalls the loop.
                # exclusive (an flock on the port): a second server started on this rig by
                # mistake, under another station name, must not fight this one over the pads'
                # pressure (a carried object would drop); its open fails instead.
                s: SerialPort = serial.Serial(
                    port, baud, timeout=0, write_timeout=0.05, exclusive=True
                )
                return s

            self._open_port = open_serial
        if self._serial is None:
            try:
                self._open()
            except self._serial_errors as exc:
                raise DeviceError(f"{self.name}: cannot open {self.port}: {exc}") from exc
        self._wanted = True
        self._write(self._clock())

    def close(self) -> None:
        self._wanted = False
        self._drop_port()

    @property
    def connected(self) -> bool:
        """True while the port is open (the last write, if any, succeeded)."""
        return self._serial is not None

    def _open(self) -> None:
        assert self._open_port is not None
        self._serial = self._open_port(self.port, self.baud)
        log.info("%s: port open", self.name)

    def _drop_port(self) -> None:
        s, self._serial = self._serial, None
        if s is not None:
            try:
                s.close()
            except self._serial_errors:
                log.debug("%s: error closing a vanished port", self.name, exc_info=True)

    # --- commands ------------------------------------------------------------------------------
    def set_pressure_psi(self, pressure_psi: float) -> float:
        """Command a pad pressure; returns the (clamped) setpoint. Never blocks the loop.

        Raises:
            ValueError: a non-finite setpoint (refused; the previous one stays).
            DeviceNotConnected: before ``connect()``.
        """
        if not math.isfinite(pressure_psi):
            raise ValueError("pressure setpoint must be finite")
        if not self._wanted:
            raise DeviceNotConnected(f"{self.name} is not connected")
        self._commanded_psi = self.calibration.clamp_psi(pressure_psi)
        self.poll()
        return self._commanded_psi

    @property
    def commanded_psi(self) -> float:
        """The setpoint last commanded [psi]. The regulator has no sensor: this is not measured."""
        return self._commanded_psi

    @property
    def last_sent_psi(self) -> float | None:
        """The setpoint of the last frame that reached the port (None before any)."""
        return self._sent_psi

    def poll(self) -> None:
        """Send what is due: a pending change the rate limit held back, a keep-alive, or a
        reconnection attempt. Call once per control tick."""
        if not self._wanted:
            return
        now = self._clock()
        if self._serial is None:
            if now < self._next_reconnect_s:
                return
            try:
                self._open()
            except self._serial_errors as exc:
                self._next_reconnect_s = now + self.reconnect_interval_s
                log.debug("%s: still gone: %s", self.name, exc)
                return
            self.reconnects += 1
            log.warning("%s: reconnected", self.name)
            # Whatever the board had was lost with it: send the setpoint now, ignoring the limit.
            self._sent_volts = None
            self._write(now)
            return
        volts = self.calibration.volts_for(self._commanded_psi)
        since_s = now - self._last_write_s
        changed = self._sent_volts is None or abs(volts - self._sent_volts) >= 0.005
        if (changed and since_s >= self.min_interval_s) or since_s >= self.keepalive_s:
            self._write(now)

    def _write(self, now: float) -> None:
        if self._serial is None:
            return
        psi = self._commanded_psi
        volts = self.calibration.volts_for(psi)
        try:
            self._serial.write(encode_frame(volts))
            self._serial.flush()
        except self._serial_errors as exc:
            log.warning("%s: write failed (%s); will reconnect", self.name, exc)
            self._drop_port()
            self._next_reconnect_s = now + self.reconnect_interval_s
            return
        self._sent_volts = volts
        self._sent_psi = psi
        self._last_write_s = now
        self.frames_sent += 1
