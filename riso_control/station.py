"""A station: one robot cell (a backend) with its controller, input mapping and trial segmentation.

This is the one per-tick path every caller uses: the server's real-time loop, its as-fast-as-
possible simulated runs, and the study simulator. The server adds timing, the database and the
WebSocket around it; it never computes a command itself.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Protocol

from riso_control.controller import Controller, TickRecord
from riso_control.input_mapping import GamepadSnapshot, InputMapping, OperatorCommand
from riso_control.records import ObjectView, RobotCommand, RobotState, WorldEvent
from riso_control.sim.world import Simulator
from riso_control.trials import TrialChange, TrialSegmenter, TrialState

log = logging.getLogger(__name__)


class Backend(Protocol):
    """Whatever moves: the simulator or the real rig, behind one shape."""

    dt_s: float

    def read_state(self) -> RobotState: ...

    def send(self, command: RobotCommand) -> None: ...

    def advance(self) -> list[WorldEvent]:
        """Let one period pass; return what happened in the world meanwhile."""
        ...

    def objects(self) -> list[ObjectView]: ...

    def clear_object(self, name: str) -> None:
        """The experimenter has taken this object off the table."""
        ...


class SimBackend:
    """The embedded simulator as a backend: ``advance`` steps it by one period."""

    def __init__(self, sim: Simulator) -> None:
        self.sim = sim
        self.dt_s = sim.config.dt_s

    def read_state(self) -> RobotState:
        return self.sim.state()

    def send(self, command: RobotCommand) -> None:
        self.sim.apply(command)

    def advance(self) -> list[WorldEvent]:
        return self.sim.step()

    def objects(self) -> list[ObjectView]:
        return self.sim.object_views()

    def clear_object(self, name: str) -> None:
        self.sim.clear_object(name)


@dataclass(frozen=True)
class StationTick:
    """One tick's outcome, for logging and streaming."""

    record: TickRecord
    command: RobotCommand
    operator: OperatorCommand
    snapshot: GamepadSnapshot
    events: list[WorldEvent] = field(default_factory=list)
    trials: TrialChange = TrialChange()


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

    def tick(self, snapshot: GamepadSnapshot | None) -> StationTick:
        """One control period. ``None`` means no live input: the arm holds still.

        The order is the hardware's: read the state, decide, command, let the period pass.
        """
        state = self.backend.read_state()
        self.state = state
        snap = snapshot if snapshot is not None else GamepadSnapshot.neutral()
        operator = (
            self.mapping.map(snap, self._previous, self.backend.dt_s)
            if snapshot is not None
            else OperatorCommand.idle()
        )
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
