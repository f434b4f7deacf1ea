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
import itertools
import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import Any

from riso_control.controller import ControllerConfig
from riso_control.input_mapping import GamepadSnapshot
from riso_control.station import Station, StationTick
from server.db.sample_writer import SampleWriter
from server.loop.recording import DbWorker, RunRecorder

log = logging.getLogger(__name__)

Clock = Callable[[], float]
#: Overruns are reported at most this often (ours: once a minute keeps a long session readable).
OVERRUN_LOG_PERIOD_S = 60.0


@dataclass(frozen=True)
class InputSample:
    """The operator's latest snapshot and when it arrived (loop clock)."""

    snapshot: GamepadSnapshot
    seq: int
    arrived_s: float
    run_id: int
    #: The operator socket that sent it, or ``None`` for an in-process source (tests, bench).
    console_id: int | None = None
    #: Cumulative presses per button since that socket opened, as the console counted them;
    #: the loop turns them into presses since the last applied tick.
    press_totals: tuple[int, ...] | None = None


@dataclass
class ConsoleStatus:
    """What the console last said about itself; any ``False`` stops the arm."""

    visible: bool = True
    gamepad_connected: bool = True
    connected: bool = False


@dataclass
class SocketConsole:
    """One operator socket's own console state (each browser tab has its own).

    Attributes:
        console_id: The socket's id on this loop.
        run_id: The run whose token opened it.
        visible: Whether its page is visible.
        gamepad_connected: Whether its pad (or the keyboard) is present.
        taken_over: Set when another console of the run took control away from this one.
    """

    console_id: int
    run_id: int
    visible: bool = True
    gamepad_connected: bool = True
    taken_over: bool = False


@dataclass(frozen=True)
class LoopView:
    """An immutable view of the loop for readers on other threads (WebSocket, REST, viewer)."""

    tick: StationTick | None
    run_id: int | None
    run_status: str
    seq: int
    input_fresh: bool
    objects: tuple[Any, ...] = ()
    #: The socket whose frame ``seq`` is (``None`` for an in-process source or none yet). Each
    #: console numbers its own frames from 1, so a seq alone does not say whose it is.
    seq_console_id: int | None = None
    #: The trial under way, if any: index, object (once lifted) and start time [s].
    trial: dict[str, Any] | None = None
    #: Storage faults the operator must see now (from the sample writer).
    alerts: tuple[str, ...] = ()
    #: The station this loop drives.
    station: str = ""
    #: The tick's time on the run's clock [s] (as stored in its sample) while recording.
    run_t_s: float | None = None
    #: The configuration of the controller that computed the tick (frozen; shared, not copied).
    controller: ControllerConfig | None = None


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
        self._applied_console_id: int | None = None
        self._requests: queue.SimpleQueue[tuple[Callable[[], Any], Future[Any]]] = (
            queue.SimpleQueue()
        )
        self._active: ActiveRun | None = None
        self._view = LoopView(None, None, "idle", -1, False)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.listeners: list[Callable[[LoopView], None]] = []
        self._last_overrun_log_s = -1e9
        self._overruns_unreported = 0
        self._worst_overrun_s = 0.0
        self._sockets = 0
        # Operator sockets, each with its own state, and which one controls each run. Written by
        # the WebSocket handlers under the lock; the loop reads one dict entry per tick.
        self._console_lock = threading.Lock()
        self._console_ids = itertools.count(1)
        self._consoles: dict[int, SocketConsole] = {}
        self._controllers: dict[int, int] = {}
        #: The previous tick's start on the loop clock [s] (None before the first tick).
        self._last_tick_s: float | None = None
        #: The station's name, shown in every view (set by the server context).
        self.station_name = ""
        #: Gamepad frames handed in since start (the browser tests compare it to the send rate).
        self.input_frames = 0
        # The press totals already consumed or refused, per operator socket (None: an
        # in-process source). A socket's totals run from its opening, so what it pressed while
        # it only watched (a viewer tab, a ready run's tab) must be counted as spent, or it
        # would all fire in the first tick after the socket gains control.
        self._press_bases: dict[int | None, tuple[int, ...]] = {}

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
                self._note_overrun(now, deviation)
                next_s = now
            try:
                self.step(now)
            except Exception:
                # Nothing may stop the loop: a failing tick holds the arm still and carries on.
                log.exception("control tick failed; holding the arm")
                self._hold_after_error()
            next_s += self.period_s

    def _note_overrun(self, now: float, late_s: float) -> None:
        """Counts an overrun; says so at most once a minute, as a count and the worst.

        One line per overrun flooded the terminal (1,266 in one session). The summary is a
        warning while a run is being recorded (that is when a late tick matters), debug
        otherwise. A burst is reported at once if none was reported for a minute, so the first
        sign of trouble is never held back.
        """
        self._overruns_unreported += 1
        self._worst_overrun_s = max(self._worst_overrun_s, late_s)
        since_s = now - self._last_overrun_log_s
        if since_s < OVERRUN_LOG_PERIOD_S:
            return
        recording = self._active is not None and self._active.recorder is not None
        log.log(
            logging.WARNING if recording else logging.DEBUG,
            "control loop: %d overrun(s) since the last report, the worst %.1f ms late "
            "(%d in total)",
            self._overruns_unreported,
            self._worst_overrun_s * 1e3,
            self.stats.overruns,
        )
        self._last_overrun_log_s = now
        self._overruns_unreported = 0
        self._worst_overrun_s = 0.0

    # --- requests from other threads -----------------------------------------------------------
    def call(self, fn: Callable[[], Any], timeout_s: float = 5.0) -> Any:
        """Run ``fn`` on the loop thread before the next tick and return its result."""
        if not self.running:
            return fn()
        fut: Future[Any] = Future()
        self._requests.put((fn, fut))
        return fut.result(timeout=timeout_s)

    def submit_input(
        self,
        run_id: int,
        snapshot: GamepadSnapshot,
        seq: int,
        console_id: int | None = None,
        *,
        press_totals: tuple[int, ...] | None = None,
    ) -> bool:
        """The operator's newest snapshot (atomic reference swap; never blocks).

        Args:
            run_id: The run the snapshot is for.
            snapshot: The pad's state.
            seq: The console's sequence number.
            console_id: The socket that sent it (:meth:`open_console`); ``None`` for an
                in-process source, which the process-wide :attr:`console` gates instead.
            press_totals: presses per button since that socket opened (17 counts), so that a
                snapshot replaced before any tick read it loses none of its presses.

        Returns:
            ``False`` when ignored: the run is not the one loaded on the loop, or the socket does
            not control its run (a viewer, or a tab whose control was taken over).
        """
        self.input_frames += 1
        active = self._active
        if (active is None or active.run_id != run_id) or (
            console_id is not None and self._controllers.get(run_id) != console_id
        ):
            # Another run's console (a ready run's tab left open) never takes the input slot
            # of the run on the robot, nor does a socket that does not control its run. Its
            # presses are spent all the same (see _press_bases).
            if press_totals is not None:
                self._spend_presses(console_id, press_totals)
            return False
        self._input = InputSample(snapshot, seq, self.clock(), run_id, console_id, press_totals)
        return True

    # --- operator sockets ----------------------------------------------------------------------
    def open_console(self, run_id: int) -> int:
        """Registers an operator socket of ``run_id``; it controls the run if none does yet.

        Returns:
            The socket's console id (for :meth:`close_console`, :meth:`takeover`...).
        """
        with self._console_lock:
            console_id = next(self._console_ids)
            self._consoles[console_id] = SocketConsole(console_id, run_id)
            self._controllers.setdefault(run_id, console_id)
            return console_id

    def close_console(self, console_id: int) -> None:
        """The socket closed. If it controlled its run, the run's oldest other socket (a tab
        still open) takes control: closing one tab never leaves the other frozen."""
        with self._console_lock:
            console = self._consoles.pop(console_id, None)
            self._press_bases.pop(console_id, None)
            if console is None:
                return
            if self._controllers.get(console.run_id) == console_id:
                others = [c for c in self._consoles.values() if c.run_id == console.run_id]
                if others:
                    self._controllers[console.run_id] = min(c.console_id for c in others)
                else:
                    del self._controllers[console.run_id]
                sample = self._input
                if sample is not None and sample.console_id == console_id:
                    # The gone socket's stick must not be replayed by the next controller.
                    self._input = None

    def takeover(self, console_id: int) -> None:
        """The socket asked for control of its run explicitly; the former controller becomes
        a viewer and is told so (:meth:`console_role` reports ``taken_over``)."""
        with self._console_lock:
            console = self._consoles.get(console_id)
            if console is None:
                return
            previous = self._controllers.get(console.run_id)
            if previous == console_id:
                return
            if previous is not None and previous in self._consoles:
                self._consoles[previous].taken_over = True
            self._controllers[console.run_id] = console_id
            console.taken_over = False
            sample = self._input
            if sample is not None and sample.console_id == previous:
                self._input = None

    def console_role(self, console_id: int) -> tuple[str, bool]:
        """``("controller" | "viewer", taken_over)`` of a socket."""
        with self._console_lock:
            console = self._consoles.get(console_id)
            if console is None:
                return "viewer", False
            role = "controller" if self._controllers.get(console.run_id) == console_id else "viewer"
            return role, console.taken_over

    def set_socket_status(
        self, console_id: int, *, visible: bool | None = None, gamepad: bool | None = None
    ) -> None:
        """What one socket's page says about itself; it matters only while that socket
        controls the running run."""
        with self._console_lock:
            console = self._consoles.get(console_id)
            if console is None:
                return
            if visible is not None:
                console.visible = visible
            if gamepad is not None:
                console.gamepad_connected = gamepad

    def console_states(self) -> tuple[tuple[int, int, bool, bool, bool], ...]:
        """Every socket as (console id, run id, visible, pad present, controls its run)."""
        with self._console_lock:
            return tuple(
                (c.console_id, c.run_id, c.visible, c.gamepad_connected,
                 self._controllers.get(c.run_id) == c.console_id)
                for c in self._consoles.values()
            )  # fmt: skip

    def sockets_of_run(self, run_id: int) -> int:
        with self._console_lock:
            return sum(1 for c in self._consoles.values() if c.run_id == run_id)

    @property
    def console_connected(self) -> bool:
        """Whether the loaded run has a controlling console (or the in-process one is on)."""
        active = self._active
        if active is not None and active.run_id in self._controllers:
            return True
        return self.console.connected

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
        recorder.close_open_trials(reason, recorder.run_t(self.station.state.t_s))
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
    def _take_presses(self, sample: InputSample | None) -> tuple[int, ...] | None:
        """Presses since ``sample``'s source last had its totals consumed or refused (loop
        thread).

        Presses are consumed whether or not the tick applies them: a tap while the run is not
        running, or the console hidden, must not fire later when input resumes.
        """
        if sample is None or sample.press_totals is None:
            return None
        return self._spend_presses(sample.console_id, sample.press_totals)

    def _spend_presses(self, console_id: int | None, totals: tuple[int, ...]) -> tuple[int, ...]:
        """The presses in ``totals`` beyond the source's base, which then covers them.

        The loop thread (a consumed sample) and a socket's handler (a refused frame) both spend;
        the base only ever grows (an element-wise maximum), so their order cannot replay a
        press, and a count that went down presses nothing.
        """
        with self._console_lock:
            base = self._press_bases.get(console_id)
            if base is None or len(base) != len(totals):
                base = (0,) * len(totals)
            pairs = list(zip(totals, base, strict=True))
            self._press_bases[console_id] = tuple(max(t, b) for t, b in pairs)
        return tuple(max(0, t - b) for t, b in pairs)

    def _fresh_input(self, now: float, sample: InputSample | None = None) -> InputSample | None:
        sample = self._input if sample is None else sample
        active = self._active
        if sample is None or active is None or sample.run_id != active.run_id:
            return None
        if active.status != "running":
            return None
        if not self.writer.keeping_samples:
            # No sample can be kept anywhere: hold the arm rather than move unrecorded.
            return None
        # Judged a period ahead: an input is used only if it will still be fresh at the end of
        # this period, so the zero command goes out no later than input_timeout_s after it.
        if now + self.period_s - sample.arrived_s > self.input_timeout_s + 1e-9:
            return None
        if sample.console_id is None:
            c = self.console
            if not (c.visible and c.gamepad_connected and c.connected):
                return None
            return sample
        # A socket's input counts only while that socket controls the run, and only its own
        # page's visibility and pad gate it: another tab, or another run's console, cannot.
        if self._controllers.get(active.run_id) != sample.console_id:
            return None
        console = self._consoles.get(sample.console_id)
        if console is None or not (console.visible and console.gamepad_connected):
            return None
        return sample

    def step(self, now: float) -> StationTick:
        """One tick (public for tests that drive the loop with their own clock).

        Args:
            now: The tick's start on the loop clock [s]; the measured period is the time since
                the previous tick's start.
        """
        loop_dt_s = self.period_s if self._last_tick_s is None else now - self._last_tick_s
        self._last_tick_s = now
        while True:
            try:
                fn, fut = self._requests.get_nowait()
            except queue.Empty:
                break
            try:
                fut.set_result(fn())
            except Exception as exc:
                fut.set_exception(exc)
        latest = self._input
        presses = self._take_presses(latest)
        sample = self._fresh_input(now, latest) if latest is not None else None
        if sample is not None and (
            sample.seq != self._applied_seq or sample.console_id != self._applied_console_id
        ):
            self._applied_seq = sample.seq
            self._applied_console_id = sample.console_id
            self.stats.add_latency(now - sample.arrived_s)
        snapshot = None
        if sample is not None:
            snapshot = sample.snapshot
            if presses is not None:
                snapshot = replace(snapshot, presses=presses)
        # The input's hold time is the loop's real period, so that ticks skipped on a loaded
        # machine do not shorten a held trigger; bounded (ours: five periods, 2 N at full
        # trigger) so that a stall never turns into one large step of grip force.
        input_dt_s = min(max(loop_dt_s, 0.0), 5 * self.period_s)
        tick = self.station.tick(snapshot, input_dt_s)
        self.stats.ticks += 1
        active = self._active
        rec = active.recorder if active is not None else None
        if rec is not None:
            if rec.loop_t0_s is None:
                # The run's clock is the loop's: the first recorded tick is the run's resume
                # point and every later t_s is real time since, so that late ticks show.
                rec.loop_t0_s = now - rec.resume_t_s
            rec.record(tick, loop_dt_s, t_s=now - rec.loop_t0_s, started_unix_s=time.time())
        self._publish(
            tick,
            input_fresh=sample is not None,
            run_t_s=None if rec is None or rec.loop_t0_s is None else now - rec.loop_t0_s,
        )
        return tick

    def _publish(
        self, tick: StationTick | None, *, input_fresh: bool = False, run_t_s: float | None = None
    ) -> None:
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
                "started_t_s": rec.run_t(current.started_t_s),
            }
        self._view = LoopView(
            tick=tick,
            run_id=active.run_id if active else None,
            run_status=active.status if active else "idle",
            seq=self._applied_seq,
            input_fresh=input_fresh,
            seq_console_id=self._applied_console_id,
            objects=objects,
            trial=trial,
            alerts=self.writer.alerts,
            station=self.station_name,
            run_t_s=run_t_s,
            controller=self.station.controller.config,
        )
        for listener in self.listeners:
            listener(self._view)

    def _hold_after_error(self) -> None:
        try:
            self.station.controller.latch_estop()
        except Exception:
            log.exception("could not latch the e-stop after a failed tick")
