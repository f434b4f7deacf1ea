"""A station: one robot cell (a backend) with its controller, input mapping and trial segmentation.

This is the one per-tick path every caller uses: the server's real-time loop, its as-fast-as-
possible simulated runs, and the study simulator. The server adds timing, the database and the
WebSocket around it; it never computes a command itself.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from riso_control import _native
from riso_control.backends.base import Backend
from riso_control.controller import Controller, TickRecord
from riso_control.input_mapping import GamepadSnapshot, InputMapping, OperatorCommand
from riso_control.records import ObjectView, RobotCommand, RobotState, WorldEvent
from riso_control.trials import TrialChange, TrialSegmenter, TrialState

log = logging.getLogger(__name__)
_NO_TRIAL_CHANGE = TrialChange()


@dataclass(frozen=True, init=False)
class StationTick:
    """One tick's outcome, for logging and streaming: the controller's ``TickRecord`` (the
    tick's state, the one schema every layer reads) and what the station did around it (the
    command sent, the operator's input, the world's events, the trial that started or ended).

    It holds no field of its own that repeats the record's: it is a container, not a second
    shape of a tick.
    """

    record: TickRecord
    command: RobotCommand
    operator: OperatorCommand
    snapshot: GamepadSnapshot
    events: list[WorldEvent] = field(default_factory=list)
    trials: TrialChange = _NO_TRIAL_CHANGE

    # An explicit __init__ (the dataclass's own is not generated): compiled, it sets the fields
    # directly, where the generated one stays interpreted (riso_control/_native.py).
    def __init__(
        self,
        record: TickRecord,
        command: RobotCommand,
        operator: OperatorCommand,
        snapshot: GamepadSnapshot,
        events: list[WorldEvent] | None = None,
        trials: TrialChange = _NO_TRIAL_CHANGE,
    ) -> None:
        object.__setattr__(self, "record", record)
        object.__setattr__(self, "command", command)
        object.__setattr__(self, "operator", operator)
        object.__setattr__(self, "snapshot", snapshot)
        object.__setattr__(self, "events", [] if events is None else events)
        object.__setattr__(self, "trials", trials)


class Station:
    """Runs the shared-control pipeline for one backend, one tick at a time."""

    def __init__(
        self,
        backend: Backend,
        controller: Controller,
        mapping: InputMapping | None = None,
        *,
        trial_timeout_s: float = 90.0,
        clear_failed_objects: bool = True,
    ) -> None:
        self.backend = backend
        self.controller = controller
        self.mapping = mapping or InputMapping()
        self.segmenter = TrialSegmenter(timeout_s=trial_timeout_s)
        self.clear_failed_objects = clear_failed_objects
        self._previous: GamepadSnapshot | None = None
        self.controller.set_objects(backend.objects())
        self.last: StationTick | None = None
        # A trial ended between ticks (by give_up) is reported with the next tick.
        self._ended_between_ticks: TrialState | None = None
        self.state: RobotState = backend.read_state()
        # The last mapping's inputs and result: see _map.
        self._mapped: tuple[InputMapping, GamepadSnapshot, GamepadSnapshot | None, float] | None
        self._mapped = None
        self._mapped_command = OperatorCommand.idle()

    def tick(
        self, snapshot: GamepadSnapshot | None, input_dt_s: float | None = None
    ) -> StationTick:
        """One control period. ``None`` means no live input: the arm holds still.

        The order is the hardware's: read the state, decide, command, let the period pass.

        Args:
            snapshot: the operator's input, or ``None``.
            input_dt_s: the time the input was held for [s], when a real-time caller measured
                it (a loop that skipped late ticks); the backend's period otherwise. A held
                trigger then changes the grip force at its documented rate per second of wall
                time, not per tick the loop managed to run.
        """
        state = self.backend.read_state()
        self.state = state
        snap = snapshot if snapshot is not None else GamepadSnapshot.neutral()
        dt_s = self.backend.dt_s if input_dt_s is None else input_dt_s
        operator = self._map(snap, dt_s) if snapshot is not None else OperatorCommand.idle()
        # Edges are judged against the last snapshot that was applied; a gap in the input must
        # not turn a held button into a fresh press when input resumes.
        self._previous = snap if snapshot is not None else self._previous
        command, record = self.controller.tick(state, operator)
        self.backend.send(command)
        events = self.backend.advance()
        change = self.segmenter.update(record, events)
        if self._ended_between_ticks is not None:
            change = TrialChange(change.started, change.ended or self._ended_between_ticks)
            self._ended_between_ticks = None
        if events or change.ended is not None:
            self._after_world_change(change)
        tick = StationTick(record, command, operator, snap, events, change)
        self.last = tick
        return tick

    def _map(self, snap: GamepadSnapshot, dt_s: float) -> OperatorCommand:
        """``self.mapping.map(snap, previous, dt_s)``, reusing the last result for the same inputs.

        A source slower than the loop (the browser console at its frame rate, the simulated
        operator at 60 Hz) hands the same snapshot to several ticks in a row. The mapping is
        pure and snapshots and commands are immutable, so the same (mapping, snapshot,
        previous snapshot, period) gives the same command, which those ticks can share.
        """
        key = (self.mapping, snap, self._previous, dt_s)
        last = self._mapped
        if (
            last is None
            or last[0] is not key[0]
            or last[1] is not snap
            or last[2] is not key[2]
            or last[3] != dt_s
        ):
            self._mapped = key
            self._mapped_command = self.mapping.map(snap, self._previous, dt_s)
        return self._mapped_command

    def give_up(self, reason: str = "gave_up", *, object_name: str | None = None) -> TrialChange:
        """End the current trial as a failure (the operator or experimenter abandons it).

        Args:
            reason: the failure reason recorded with the trial.
            object_name: the object that was attempted, when known (otherwise the robot's
                inference stands in for it).
        """
        ended = self.segmenter.give_up(self.state.t_s, reason, object_name=object_name)
        change = TrialChange(None, ended)
        self._after_world_change(change)
        if ended is not None:
            self._ended_between_ticks = ended
        return change

    def _after_world_change(self, change: TrialChange) -> None:
        ended = change.ended
        failed = ended is not None and ended.object is not None and not ended.success
        if failed and self.clear_failed_objects:
            # After a failed attempt the experimenter removes the object, as in the study.
            assert ended is not None and ended.object is not None
            self.backend.clear_object(ended.object)
        self.controller.set_objects(self.backend.objects())

    @property
    def remaining_objects(self) -> list[ObjectView]:
        return [o for o in self.backend.objects() if o.status == "table"]


# Compiled (riso_control/_native.py), these need their own pickling.
_native.pickle_by_fields(StationTick)
