"""The shape every station backend has: the simulator and the rig look the same to a station."""

from __future__ import annotations

from typing import Protocol

from riso_control.records import ObjectView, RobotCommand, RobotState, WorldEvent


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
