"""Trial segmentation: cut a run's ticks into one trial per object attempt.

A trial starts when the operator begins to move (toward an object) after the previous trial
ended, and ends when the object it lifted lands in the bin (success), lands anywhere else
(failure: dropped), or when the operator or experimenter gives up (failure). The segmenter is fed
the controller's tick records and the backend's world events and is the same for the simulator
and for the rig.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

from riso_control import _native
from riso_control.controller import TickRecord
from riso_control.records import WorldEvent

Outcome = Literal["success", "dropped", "gave_up", "timeout", "not_lifted"]


@dataclass
class TrialState:
    """A trial as it is recorded, open or closed."""

    index: int
    started_t_s: float
    object: str | None = None
    grasp: str | None = None
    inferred: tuple[str, str] | None = None
    ended_t_s: float | None = None
    success: bool | None = None
    failure_reason: str | None = None
    items_delivered: int = 0
    lifted_t_s: float | None = None
    events: list[str] = field(default_factory=list)

    @property
    def open(self) -> bool:
        return self.ended_t_s is None


@dataclass(frozen=True)
class TrialChange:
    """What changed this tick: a trial started and/or one ended."""

    started: TrialState | None = None
    ended: TrialState | None = None


#: Most ticks neither start nor end a trial; the change is immutable, so they share one.
_NO_CHANGE = TrialChange()


class TrialSegmenter:
    """Feed it every tick; it says when trials start and end."""

    def __init__(self, *, timeout_s: float = 90.0, first_index: int = 0) -> None:
        self.timeout_s = timeout_s
        self.trials: list[TrialState] = []
        self._next_index = first_index
        self.current: TrialState | None = None
        # The last record's inference and what it was read from: the controller replaces its
        # belief when it changes and never writes into it, so the same belief array and object
        # names give the same answer (most ticks without input do not step the belief).
        self._inferred_of: tuple[object, object] = (None, None)
        self._inferred: tuple[str, str] | None = None

    def update(self, record: TickRecord, events: Sequence[WorldEvent]) -> TrialChange:
        started: TrialState | None = None
        ended: TrialState | None = None
        if self.current is None and (record.input_active or events):
            self.current = TrialState(self._next_index, record.t_s)
            self._next_index += 1
            self.trials.append(self.current)
            started = self.current
        cur = self.current
        if cur is None:
            return _NO_CHANGE
        if cur.inferred is None or cur.lifted_t_s is None:
            of = self._inferred_of
            if record.belief is not of[0] or record.objects is not of[1]:
                self._inferred_of = (record.belief, record.objects)
                self._inferred = record.inferred()
            cur.inferred = self._inferred
        for ev in events:
            cur.events.append(f"{ev.t_s:.2f} {ev.kind} {ev.object} {ev.where}".strip())
            if ev.kind == "lifted" and cur.lifted_t_s is None:
                cur.object, cur.grasp, cur.lifted_t_s = ev.object, ev.grasp, ev.t_s
            elif ev.kind == "landed" and ev.object == cur.object:
                if ev.where == "bin":
                    cur.items_delivered += ev.items
                    ended = self._close(cur, record.t_s, True, None)
                else:
                    ended = self._close(cur, record.t_s, False, "dropped")
                break
        if ended is None and record.t_s - cur.started_t_s > self.timeout_s:
            ended = self._close(cur, record.t_s, False, "timeout")
        if started is None and ended is None:
            return _NO_CHANGE
        return TrialChange(started, ended)

    def give_up(
        self, t_s: float, reason: str = "gave_up", *, object_name: str | None = None
    ) -> TrialState | None:
        """The operator or experimenter abandons the current object."""
        if self.current is None:
            if object_name is None:
                return None
            # Given up before any input at all: still one failed attempt at that object.
            self.current = TrialState(self._next_index, t_s)
            self._next_index += 1
            self.trials.append(self.current)
        if object_name is not None and self.current.object is None:
            self.current.object = object_name
        return self._close(self.current, t_s, False, reason)

    def _close(self, cur: TrialState, t_s: float, success: bool, reason: str | None) -> TrialState:
        cur.ended_t_s = t_s
        cur.success = success
        cur.failure_reason = reason
        if cur.object is None and cur.inferred is not None:
            # Nothing was lifted: attribute the attempt to the object the robot believed in.
            cur.object = cur.inferred[0]
            cur.grasp = cur.inferred[1]
            if reason == "timeout":
                cur.failure_reason = "timeout"
        self.current = None
        return cur


# Compiled (riso_control/_native.py), these need their own pickling.
_native.pickle_by_fields(TrialChange)
