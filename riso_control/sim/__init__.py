"""The embedded simulator, the default backend when no robot is attached."""

from riso_control.records import WorldEvent
from riso_control.scene import Box2, Placement, SceneGeometry, random_layout
from riso_control.sim.world import SimConfig, Simulator

__all__ = [
    "Box2",
    "Placement",
    "SceneGeometry",
    "SimConfig",
    "Simulator",
    "WorldEvent",
    "random_layout",
]
