"""The embedded simulator, the default backend when no robot is attached."""

from riso_control.records import WorldEvent
from riso_control.sim.world import (
    Box2,
    Placement,
    SceneGeometry,
    SimConfig,
    Simulator,
    random_layout,
)

__all__ = [
    "Box2",
    "Placement",
    "SceneGeometry",
    "SimConfig",
    "Simulator",
    "WorldEvent",
    "random_layout",
]
