"""The real-time control loop: one thread, a fixed period on the monotonic clock.

Everything the loop does per tick is in ``riso_control.Station`` and ``RunRecorder``; this module
adds the clock, the operator's input with its watchdog, the e-stop latch, the run lifecycle and
the figures a lab needs to trust the timing (period deviation, overruns, input latency).
Requests from other threads (start a run, e-stop, new input) are handed over through a lock-free
queue or an atomic reference and applied at the start of the next tick, so the station is only
ever touched by the loop thread.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

from riso_control.input_mapping import GamepadSnapshot
from riso_control.station import Station, StationTick
from server.recording import DbWorker, RunRecorder
from server.sample_writer import SampleWriter

log = logging.getLogger(__name__)

Clock = Callable[[], float]


@dataclass(frozen=True)
class InputSample:
    """The operator's latest snapshot and when it arrived (loop clock)."""

    snapshot: GamepadSnapshot
    seq: int
    arrived_s: float
    run_id: int


@dataclass
class ConsoleStatus:
    """What the console last said about itself; any ``False`` stops the arm."""

    visible: bool = True
    gamepad_connected: bool = True
    connected: bool = False


@dataclass(frozen=True)
class LoopView:
    """An immutable view of the loop for readers on other threads (WebSocket, REST, viewer)."""

    tick: StationTick | None
    run_id: int | None
    run_status: str
    seq: int
    input_fresh: bool
    objects: tuple[Any, ...] = ()
    #: The trial under way, if any: index, object (once lifted) and start time [s].
    trial: dict[str, Any] | None = None


@dataclass
class LoopStats:
    """Timing figures over the last ``window`` ticks."""

    window: int = 60_000
    deviations_s: collections.deque[float] = field(default_factory=collections.deque)
    latencies_s: collections.deque[float] = field(default_factory=collections.deque)
    overruns: int = 0
    ticks: int = 0
    started_s: float = 0.0

    def add_deviation(self, dev_s: float) -> None:
        self.deviations_s.append(dev_s)
        if len(self.deviations_s) > self.window:
            self.deviations_s.popleft()

    def add_latency(self, lat_s: float) -> None:
        self.latencies_s.append(lat_s)
        if len(self.latencies_s) > self.window:
            self.latencies_s.popleft()

    def reset(self, now_s: float) -> None:
        self.deviations_s.clear()
        self.latencies_s.clear()
        self.overruns = 0
        self.ticks = 0
        self.started_s = now_s


@dataclass
class ActiveRun:
    run_id: int
    recorder: RunRecorder | None
    status: str


class ControlLoop:
    """Owns the station and runs it at ``rate_hz`` on its own thread."""

    def __init__(
        self,
        station: Station,
        *,
        writer: SampleWriter,
        db: DbWorker,
        rate_hz: float = 100.0,
        input_timeout_s: float = 0.25,
        clock: Clock = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.station = station
        self.writer = writer
        self.db = db
        self.period_s = 1.0 / rate_hz
        self.input_timeout_s = input_timeout_s
        self.clock = clock
        self.sleep = sleep
        self.stats = LoopStats()
        self.console = ConsoleStatus()
        self._input: InputSample | None = None
        self._applied_seq = -1
        self._requests: queue.SimpleQueue[tuple[Callable[[], Any], Future[Any]]] = (
            queue.SimpleQueue()
        )
        self._active: ActiveRun | None = None
        self._view = LoopView(None, None, "idle", -1, False)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.listeners: list[Callable[[LoopView], None]] = []
        self._last_overrun_log_s = -1e9
        self._sockets = 0

    # --- thread lifecycle ----------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            return
        self.stats.reset(self.clock())
        self._thread = threading.Thread(target=self._run, name="control-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        next_s = self.clock()
        while not self._stop.is_set():
            now = self.clock()
            if now < next_s:
                self.sleep(next_s - now)
                now = self.clock()
            deviation = now - next_s
            self.stats.add_deviation(deviation)
            if deviation > self.period_s:
                # A whole period late: count it, skip the missed slots rather than bunching up.
                self.stats.overruns += 1
                if now - self._last_overrun_log_s > 10.0:
                    # Counted always; said out loud only while a run is being recorded (that is
                    # when a late tick matters), and at most every 10 s.
                    recording = self._active is not None and self._active.recorder is not None
                    log.log(
                        logging.WARNING if recording else logging.DEBUG,
                        "control loop overrun: %.1f ms late (%d overruns so far)",
                        deviation * 1e3,
                        self.stats.overruns,
                    )
                    self._last_overrun_log_s = now
                next_s = now
            try:
                self.step(now)
            except Exception:
                # Nothing may stop the loop: a failing tick holds the arm still and carries on.
                log.exception("control tick failed; holding the arm")
                self._hold_after_error()
            next_s += self.period_s

    # --- requests from other threads -----------------------------------------------------------
    def call(self, fn: Callable[[], Any], timeout_s: float = 5.0) -> Any:
        """Run ``fn`` on the loop thread before the next tick and return its result."""
        if not self.running:
            return fn()
        fut: Future[Any] = Future()
        self._requests.put((fn, fut))
        return fut.result(timeout=timeout_s)

    def submit_input(self, run_id: int, snapshot: GamepadSnapshot, seq: int) -> None:
        """The operator's newest snapshot (atomic reference swap; never blocks)."""
        self._input = InputSample(snapshot, seq, self.clock(), run_id)

    def clear_input(self) -> None:
        """Forget the operator's last snapshot (the console went away; never replay it)."""
        self._input = None

    def set_console(
        self,
        *,
        visible: bool | None = None,
        gamepad: bool | None = None,
        connected: bool | None = None,
    ) -> None:
        """What the console says about itself. ``connected`` counts sockets: a second tab that
        closes must not stop the operator who is still connected."""
        if visible is not None:
            self.console.visible = visible
        if gamepad is not None:
            self.console.gamepad_connected = gamepad
        if connected is True:
            self._sockets += 1
        elif connected is False:
            self._sockets = max(0, self._sockets - 1)
        if connected is not None:
            self.console.connected = self._sockets > 0

    @property
    def view(self) -> LoopView:
        return self._view

    # --- run lifecycle (called through ``call``) -----------------------------------------------
    def load(self, run_id: int, station: Station, status: str = "ready") -> None:
        """Put a run's station on the loop (built by the caller, off the loop thread)."""
        self.station = station
        self._active = ActiveRun(run_id, None, status)
        self._input = None
        self._publish(None)

    def begin_recording(self, recorder_factory: Callable[[float], RunRecorder]) -> None:
        if self._active is None:
            raise RuntimeError("no run loaded")
        self._active.recorder = recorder_factory(self.station.state.t_s)
        self._active.status = "running"

    def end_recording(self, reason: str = "run_finished") -> RunRecorder | None:
        active = self._active
        if active is None or active.recorder is None:
            return None
        recorder = active.recorder
        t_s = self.station.state.t_s - recorder.t0_s
        recorder.close_open_trials(reason, t_s)
        active.recorder = None
        active.status = "finished"
        return recorder

    def unload(self) -> None:
        self._active = None

    @property
    def active_run_id(self) -> int | None:
        return self._active.run_id if self._active else None

    @property
    def active_status(self) -> str:
        return self._active.status if self._active else "idle"

    # --- e-stop --------------------------------------------------------------------------------
    def estop(self, source: str) -> None:
        # Latching is a plain attribute write the loop reads every tick: no need to wait a tick.
        self.station.controller.latch_estop()
        active = self._active
        if active is not None and active.recorder is not None:
            active.recorder.event(None, "estop", {"source": source})
        log.warning("e-stop latched from %s", source)

    def reset_estop(self, source: str = "dashboard") -> None:
        self.station.controller.reset_estop()
        active = self._active
        if active is not None and active.recorder is not None:
            active.recorder.event(None, "estop_reset", {"source": source})

    # --- the tick ------------------------------------------------------------------------------
    def _fresh_input(self, now: float) -> InputSample | None:
        sample = self._input
        active = self._active
        if sample is None or active is None or sample.run_id != active.run_id:
            return None
        if active.status != "running":
            return None
        # Judged a period ahead: an input is used only if it will still be fresh at the end of
        # this period, so the zero command goes out no later than input_timeout_s after it.
        if now + self.period_s - sample.arrived_s > self.input_timeout_s + 1e-9:
            return None
        c = self.console
        if not (c.visible and c.gamepad_connected and c.connected):
            return None
        return sample

    def step(self, now: float) -> StationTick:
        """One tick (public for tests that drive the loop with their own clock)."""
        while True:
            try:
                fn, fut = self._requests.get_nowait()
            except queue.Empty:
                break
            try:
                fut.set_result(fn())
            except Exception as exc:
                fut.set_exception(exc)
        sample = self._fresh_input(now)
        if sample is not None and sample.seq != self._applied_seq:
            self._applied_seq = sample.seq
            self.stats.add_latency(now - sample.arrived_s)
        tick = self.station.tick(sample.snapshot if sample is not None else None)
        self.stats.ticks += 1
        active = self._active
        if active is not None and active.recorder is not None:
            active.recorder.record(tick, self.period_s)
        self._publish(tick, input_fresh=sample is not None)
        return tick

    def _publish(self, tick: StationTick | None, *, input_fresh: bool = False) -> None:
        active = self._active
        objects = (
            tuple(self.station.backend.objects())
            if tick is None or tick.events
            else (self._view.objects or tuple(self.station.backend.objects()))
        )
        current = self.station.segmenter.current
        trial = None
        if current is not None and active is not None and active.recorder is not None:
            rec = active.recorder
            trial = {
                "index": current.index + rec.trial_offset,
                "object": current.object,
                "started_t_s": current.started_t_s - rec.t0_s,
            }
        self._view = LoopView(
            tick=tick,
            run_id=active.run_id if active else None,
            run_status=active.status if active else "idle",
            seq=self._applied_seq,
            input_fresh=input_fresh,
            objects=objects,
            trial=trial,
        )
        for listener in self.listeners:
            listener(self._view)

    def _hold_after_error(self) -> None:
        try:
            self.station.controller.latch_estop()
        except Exception:
            log.exception("could not latch the e-stop after a failed tick")
