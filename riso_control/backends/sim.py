"""The embedded simulator as a station backend."""

from __future__ import annotations

from riso_control.records import ObjectView, RobotCommand, RobotState, WorldEvent
from riso_control.sim.world import Simulator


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
