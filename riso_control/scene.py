"""The study's scene: the table, the bin, the arm's workspace and the object layouts.

One description that every layer reads: the simulator, the controller (what counts as "over the
table" for the metrics), the safety envelope (the workspace box), the rig backend, the server (a
run's layout) and the 3D view. The Panda's base stands at the origin on the table top; base
frame, metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from riso_control.catalog import ObjectSpec


@dataclass(frozen=True)
class Box2:
    """An axis-aligned rectangle in the table plane, base frame [m]."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    def contains(self, x: float, y: float) -> bool:
        return self.x_min <= x <= self.x_max and self.y_min <= y <= self.y_max

    def as_tuple(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) [m]."""
        return (self.x_min, self.x_max, self.y_min, self.y_max)

    @property
    def centre(self) -> tuple[float, float]:
        return (0.5 * (self.x_min + self.x_max), 0.5 * (self.y_min + self.y_max))


@dataclass(frozen=True)
class SceneGeometry:
    """The study table and bin. The Panda's base stands at the origin on the table top (z = 0)."""

    table: Box2 = Box2(0.20, 0.80, -0.40, 0.40)
    #: Where objects are laid out (inside the table, within reach, away from the base).
    placement: Box2 = Box2(0.34, 0.70, -0.32, 0.32)
    bin: Box2 = Box2(0.30, 0.54, -0.60, -0.42)
    bin_height_m: float = 0.10
    table_z_m: float = 0.0
    #: The box every grasp frame must stay in [m], base frame (the safety envelope's): it spans
    #: the table and the bin, and its floor is the table top.
    workspace_x_m: tuple[float, float] = (0.20, 0.80)
    workspace_y_m: tuple[float, float] = (-0.80, 0.55)
    workspace_z_m: tuple[float, float] = (0.0, 0.60)


@dataclass(frozen=True)
class Placement:
    name: str
    x_m: float
    y_m: float
    yaw_rad: float


def random_layout(
    specs: tuple[ObjectSpec, ...],
    seed: int,
    scene: SceneGeometry = SceneGeometry(),
    *,
    clearance_m: float = 0.025,
) -> list[Placement]:
    """Place every object at random on the table without overlaps (seeded, reproducible).

    Larger objects are placed first; when the table fills up before everything fits, the whole
    layout is drawn again from the same generator, so a seed always gives the same layout.

    Raises:
        ValueError: when the objects do not fit after many tries.
    """
    area = scene.placement
    for spec in specs:
        r = spec.footprint_radius_m
        if 2 * r > min(area.x_max - area.x_min, area.y_max - area.y_min):
            raise ValueError(f"the table is too crowded: {spec.name!r} is wider than the area")
    rng = np.random.default_rng(seed)
    order = sorted(range(len(specs)), key=lambda i: -specs[i].footprint_radius_m)
    for _ in range(200):
        placed: dict[int, tuple[float, float, float, float]] = {}
        for i in order:
            r = specs[i].footprint_radius_m
            for _ in range(300):
                x = float(rng.uniform(area.x_min + r, area.x_max - r))
                y = float(rng.uniform(area.y_min + r, area.y_max - r))
                if all(
                    math.hypot(x - px, y - py) >= r + pr + clearance_m
                    for px, py, pr, _ in placed.values()
                ):
                    break
            else:
                break
            yaw = float(rng.uniform(-math.pi / 2, math.pi / 2)) if specs[i].shape == "box" else 0.0
            placed[i] = (x, y, r, yaw)
        if len(placed) == len(specs):
            return [
                Placement(specs[i].name, *placed[i][:2], placed[i][3]) for i in range(len(specs))
            ]
    raise ValueError("could not place every object: the table is too crowded for this catalog")
