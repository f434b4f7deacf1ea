"""What the 3D view draws, computed without viser: a pure model of the scene for one tick.

The viewer (``server.viewer``) turns these dataclasses into viser scene nodes; everything that
decides *what* is drawn (link poses, finger gap, pad colours, object tints, belief, alignment,
arrows) lives here so that it is unit-tested without a browser. Every position is in the robot
base frame [m]; orientations are unit quaternions ``(w, x, y, z)``; colours are RGB 0-255.

Replay also lives here as pure functions: a recorded run's samples, layout, events and trials
(plain arrays and records, loaded by the viewer) are turned back into per-tick states and object
views, so that a replay is drawn by exactly the same code as the live view.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from riso_control import intent, kinematics
from riso_control.catalog import ObjectSpec
from riso_control.controller import GRASP_KINDS, GRASP_NAMES
from riso_control.physics import HandParams, PadParams
from riso_control.records import ObjectView
from riso_control.sim.world import SceneGeometry

FloatArray = npt.NDArray[np.float64]
Rgb = tuple[int, int, int]

#: Pad colours: vacuum (gripping) is blue, inflation (releasing) orange, ambient grey.
GRIP_BLUE: Rgb = (30, 100, 235)
RELEASE_ORANGE: Rgb = (245, 140, 20)
PAD_NEUTRAL: Rgb = (150, 150, 150)
#: Object tint runs from this neutral colour (p = 0) to the hot colour (p = 1).
OBJECT_COLD: Rgb = (175, 175, 170)
OBJECT_HOT: Rgb = (230, 40, 40)
ARM_COLOR: Rgb = (235, 235, 240)
JOINT_COLOR: Rgb = (60, 60, 70)
HAND_COLOR: Rgb = (225, 225, 230)
FINGER_COLOR: Rgb = (40, 40, 45)
TABLE_COLOR: Rgb = (160, 120, 80)
BIN_COLOR: Rgb = (70, 110, 160)
ARROW_COLORS: dict[str, Rgb] = {"a_h": (30, 160, 60), "a_r": (160, 60, 200), "a": (20, 20, 20)}
ALIGNMENT_COLOR: Rgb = (240, 200, 0)

#: Radii of the shape model's links and joints [m]: about the Panda's real link thickness.
LINK_RADIUS_M = 0.045
JOINT_RADIUS_M = 0.055
#: Finger slab thickness along the opening axis [m] (the Franka Hand's printed fingertips).
FINGER_THICKNESS_M = 0.012
#: Hand body (between flange and fingers) [m]: depth (TCP x), span (TCP y), height (TCP z).
HAND_BODY_M = (0.06, 0.20, 0.055)
#: Table slab thickness [m]; its top is at the table's z.
TABLE_THICKNESS_M = 0.03
BIN_WALL_M = 0.01


class TickLike(Protocol):
    """What the scene needs from a tick: ``riso_control.controller.TickRecord`` or a replay."""

    @property
    def q_rad(self) -> FloatArray: ...
    @property
    def a_h(self) -> FloatArray: ...
    @property
    def a_r(self) -> FloatArray: ...
    @property
    def a(self) -> FloatArray: ...
    @property
    def alpha(self) -> float: ...
    @property
    def belief(self) -> FloatArray: ...
    @property
    def objects(self) -> tuple[str, ...]: ...
    @property
    def grasps(self) -> tuple[str, ...]: ...
    @property
    def force_n(self) -> float: ...
    @property
    def pressure_psi(self) -> float: ...
    @property
    def gripper_width_m(self) -> float: ...


@dataclass(frozen=True)
class Segment:
    """A capsule-like link: a cylinder from ``start_m`` to ``end_m`` (base frame)."""

    name: str
    start_m: FloatArray
    end_m: FloatArray
    radius_m: float
    color: Rgb

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.end_m - self.start_m))

    @property
    def centre_m(self) -> FloatArray:
        out: FloatArray = 0.5 * (self.start_m + self.end_m)
        return out

    @property
    def wxyz(self) -> FloatArray:
        """Rotation taking the cylinder's local z onto the segment direction."""
        return quat_z_to(self.end_m - self.start_m)


@dataclass(frozen=True)
class Sphere:
    name: str
    centre_m: FloatArray
    radius_m: float
    color: Rgb


@dataclass(frozen=True)
class Box:
    """An oriented box: centre, full edge lengths along its local axes, orientation."""

    name: str
    centre_m: FloatArray
    size_m: tuple[float, float, float]
    wxyz: FloatArray
    color: Rgb


@dataclass(frozen=True)
class ObjectShape:
    """One study object as drawn: catalog size, view pose, tint and label by marginal belief.

    ``shape`` is ``"box"`` (size x, y, z) or ``"cylinder"`` (rings and piles are drawn as
    cylinders of their outer diameter); ``size_m`` is (x, y, height) for boxes and
    (diameter, diameter, height) for cylinders.
    """

    name: str
    shape: str
    centre_m: FloatArray
    size_m: tuple[float, float, float]
    wxyz: FloatArray
    color: Rgb
    probability: float
    label: str
    label_position_m: FloatArray
    status: str
    visible: bool


@dataclass(frozen=True)
class Arrow:
    """An action arrow from ``start_m``; ``vector`` is the recorded action, drawn × ``scale_s``."""

    name: str
    start_m: FloatArray
    vector: FloatArray
    scale_s: float
    color: Rgb

    @property
    def end_m(self) -> FloatArray:
        out: FloatArray = self.start_m + self.scale_s * self.vector
        return out


@dataclass(frozen=True)
class AlignmentLine:
    """From the most likely grasp frame to where it must go for the most likely object."""

    object: str
    grasp: str
    probability: float
    start_m: FloatArray
    end_m: FloatArray

    @property
    def distance_m(self) -> float:
        return float(np.linalg.norm(self.end_m - self.start_m))


@dataclass(frozen=True)
class Gauge:
    name: str
    value: float
    min_value: float
    max_value: float
    unit: str


@dataclass(frozen=True)
class BeliefTable:
    """The full belief: rows are objects on the table, columns grasp types; ``p`` sums to 1."""

    objects: tuple[str, ...]
    grasps: tuple[str, ...]
    p: FloatArray

    def markdown(self) -> str:
        """A markdown table, the most likely cell in bold, rows sorted by marginal probability."""
        if self.p.size == 0:
            return "*No objects on the table.*"
        best_o, best_g = divmod(int(self.p.argmax()), self.p.shape[1])
        header = "| object | " + " | ".join(self.grasps) + " | Σ |\n"
        header += "|---|" + "---:|" * (len(self.grasps) + 1) + "\n"
        marginal = self.p.sum(axis=1)
        rows = []
        for o in np.argsort(-marginal, kind="stable"):
            cells = []
            for g in range(len(self.grasps)):
                text = f"{self.p[o, g]:.2f}"
                cells.append(f"**{text}**" if (int(o), g) == (best_o, best_g) else text)
            rows.append(f"| {self.objects[o]} | " + " | ".join(cells) + f" | {marginal[o]:.2f} |")
        return header + "\n".join(rows)


@dataclass(frozen=True)
class StaticScene:
    """What never moves: the table slab and the bin (floor and four walls)."""

    table: Box
    bin_parts: tuple[Box, ...]


@dataclass(frozen=True)
class Scene:
    """Everything drawn for one tick."""

    links: tuple[Segment, ...]
    joints: tuple[Sphere, ...]
    hand: Box
    fingers: tuple[Box, Box]
    pads: tuple[Box, ...]
    objects: tuple[ObjectShape, ...]
    arrows: tuple[Arrow, ...]
    alignment: AlignmentLine | None
    gauges: tuple[Gauge, ...]
    belief: BeliefTable
    tcp_m: FloatArray


@dataclass(frozen=True)
class SceneConfig:
    """Display settings and the geometry the drawing follows (the simulator's defaults)."""

    geometry: SceneGeometry = SceneGeometry()
    hand: HandParams = HandParams()
    pad: PadParams = PadParams()
    pads: kinematics.PadGeometry = kinematics.PadGeometry()
    pad_hover_m: float = 0.01
    #: Arrows show the action's velocity [m/s] as the distance covered in this time [s].
    arrow_scale_s: float = 1.0


# --- small geometry helpers ---------------------------------------------------------------------
def quat_from_matrix(r: FloatArray) -> FloatArray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (3, 3) (Shepperd's method)."""
    m = r
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    out = np.array(q)
    # One sign for the same rotation, so that "did it change" comparisons are meaningful.
    if out[0] < 0.0:
        out = -out
    result: FloatArray = out / np.linalg.norm(out)
    return result


def quat_z_to(direction: FloatArray) -> FloatArray:
    """Quaternion (w, x, y, z) of the shortest rotation taking +z onto ``direction``."""
    n = float(np.linalg.norm(direction))
    if n < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    d = direction / n
    w = 1.0 + d[2]
    if w < 1e-9:
        # Antiparallel: half a turn about x.
        return np.array([0.0, 1.0, 0.0, 0.0])
    q = np.array([w, -d[1], d[0], 0.0])
    result: FloatArray = q / np.linalg.norm(q)
    return result


def quat_yaw(yaw_rad: float) -> FloatArray:
    return np.array([math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad)])


def lerp_color(a: Rgb, b: Rgb, t: float) -> Rgb:
    """Linear blend of two colours, ``t`` clamped to [0, 1]."""
    t = min(max(t, 0.0), 1.0)
    return (
        round(a[0] + (b[0] - a[0]) * t),
        round(a[1] + (b[1] - a[1]) * t),
        round(a[2] + (b[2] - a[2]) * t),
    )


def pad_color(pressure_psi: float, pad: PadParams = PadParams()) -> Rgb:
    """Blue toward full vacuum (gripping), orange toward full inflation (releasing)."""
    if pressure_psi < 0.0:
        return lerp_color(PAD_NEUTRAL, GRIP_BLUE, pressure_psi / pad.pressure_min_psi)
    return lerp_color(PAD_NEUTRAL, RELEASE_ORANGE, pressure_psi / pad.pressure_max_psi)


def object_tint(probability: float) -> Rgb:
    """Object colour for a marginal probability.

    The square root stretches the low end: with 15 objects the prior is about 0.07 each, and a
    linear tint would leave every object looking the same until the belief is nearly certain.
    """
    return lerp_color(OBJECT_COLD, OBJECT_HOT, math.sqrt(min(max(probability, 0.0), 1.0)))


def marginals(belief: FloatArray, names: Sequence[str]) -> dict[str, float]:
    """P(object) = Σ_g b(o, g), by object name (objects off the table are absent)."""
    if belief.size == 0:
        return {}
    sums = belief.sum(axis=1)
    return {name: float(sums[i]) for i, name in enumerate(names)}


# --- the scene ----------------------------------------------------------------------------------
def static_scene(config: SceneConfig = SceneConfig()) -> StaticScene:
    """The table slab (top at the table's z) and the open bin standing beside it."""
    g = config.geometry
    t = g.table
    table = Box(
        "table",
        np.array(
            [
                0.5 * (t.x_min + t.x_max),
                0.5 * (t.y_min + t.y_max),
                g.table_z_m - 0.5 * TABLE_THICKNESS_M,
            ]
        ),
        (t.x_max - t.x_min, t.y_max - t.y_min, TABLE_THICKNESS_M),
        np.array([1.0, 0.0, 0.0, 0.0]),
        TABLE_COLOR,
    )
    b = g.bin
    cx, cy = b.centre
    sx, sy = b.x_max - b.x_min, b.y_max - b.y_min
    h = g.bin_height_m
    z0 = g.table_z_m
    unit = np.array([1.0, 0.0, 0.0, 0.0])
    w = BIN_WALL_M
    parts = (
        Box("bin/floor", np.array([cx, cy, z0 - 0.5 * w]), (sx, sy, w), unit, BIN_COLOR),
        Box("bin/wall_x0", np.array([b.x_min, cy, z0 + 0.5 * h]), (w, sy, h), unit, BIN_COLOR),
        Box("bin/wall_x1", np.array([b.x_max, cy, z0 + 0.5 * h]), (w, sy, h), unit, BIN_COLOR),
        Box("bin/wall_y0", np.array([cx, b.y_min, z0 + 0.5 * h]), (sx, w, h), unit, BIN_COLOR),
        Box("bin/wall_y1", np.array([cx, b.y_max, z0 + 0.5 * h]), (sx, w, h), unit, BIN_COLOR),
    )
    return StaticScene(table, parts)


def arm_segments(q_rad: FloatArray) -> tuple[tuple[Segment, ...], tuple[Sphere, ...]]:
    """The Panda as cylinders between consecutive frame origins (base → flange) and joint balls.

    Frames whose origins coincide (modified DH puts frames 1-2 and 5-6-7 on top of each other in
    places) give no segment; the count is the same for every ``q`` because link lengths are fixed.
    """
    f = kinematics.frames(q_rad)
    origins = np.vstack([np.zeros(3), f[:, :3, 3]])
    links: list[Segment] = []
    for i in range(len(origins) - 1):
        if float(np.linalg.norm(origins[i + 1] - origins[i])) < 1e-6:
            continue
        links.append(Segment(f"link{i}", origins[i], origins[i + 1], LINK_RADIUS_M, ARM_COLOR))
    joints = tuple(Sphere(f"joint{i}", origins[i], JOINT_RADIUS_M, JOINT_COLOR) for i in range(8))
    return tuple(links), joints


def gripper_parts(
    tcp: FloatArray, width_m: float, pressure_psi: float, config: SceneConfig = SceneConfig()
) -> tuple[Box, tuple[Box, Box], tuple[Box, ...]]:
    """Hand body, the two fingers and the pads for a TCP pose (4, 4).

    The fingers' inner faces are ``width_m`` apart along TCP y, their tips at the TCP; each pad is
    a square of the pad's side whose face lies on its grasp frame (``grasp_frame_positions``).
    """
    rot = tcp[:3, :3]
    pos = tcp[:3, 3]
    y_axis, z_axis = rot[:, 1], rot[:, 2]
    wxyz = quat_from_matrix(rot)
    finger_len = config.hand.finger_length_m
    body_centre = pos - (finger_len + 0.5 * HAND_BODY_M[2]) * z_axis
    hand = Box("hand", body_centre, HAND_BODY_M, wxyz, HAND_COLOR)
    fingers = []
    for k, side in enumerate((1.0, -1.0)):
        centre = (
            pos
            + side * (0.5 * width_m + 0.5 * FINGER_THICKNESS_M) * y_axis
            - 0.5 * finger_len * z_axis
        )
        fingers.append(
            Box(
                f"finger{k + 1}",
                centre,
                (config.hand.finger_width_m, FINGER_THICKNESS_M, finger_len),
                wxyz,
                FINGER_COLOR,
            )
        )
    grasp_pos = kinematics.grasp_frame_positions(tcp, width_m, config.pads)
    colour = pad_color(pressure_psi, config.pad)
    pads = tuple(
        Box(
            f"pad{k}",
            grasp_pos[k] - 0.5 * config.pad.thickness_m * z_axis,
            (config.pad.side_m, config.pad.side_m, config.pad.thickness_m),
            wxyz,
            colour,
        )
        for k in range(1, grasp_pos.shape[0])
    )
    return hand, (fingers[0], fingers[1]), pads


def object_shapes(
    views: Sequence[ObjectView],
    catalog: Mapping[str, ObjectSpec],
    probability: Mapping[str, float],
) -> tuple[ObjectShape, ...]:
    """Every object at its catalog size, posed from its view (a held one moves with the hand)."""
    out = []
    for v in views:
        spec = catalog.get(v.name)
        if spec is None:
            continue
        if spec.shape == "box":
            kind, size = "box", (spec.size_x_m, spec.size_y_m, spec.height_m)
        else:
            kind, size = "cylinder", (spec.diameter_m, spec.diameter_m, spec.height_m)
        p = probability.get(v.name, 0.0)
        on_table = v.status == "table"
        label = f"{v.name} {p:.0%}" if on_table else f"{v.name} ({v.status.replace('_', ' ')})"
        centre = np.asarray(v.centre_m, dtype=np.float64)
        out.append(
            ObjectShape(
                name=v.name,
                shape=kind,
                centre_m=centre,
                size_m=size,
                wxyz=quat_yaw(v.yaw_rad),
                color=object_tint(p) if on_table else OBJECT_COLD,
                probability=p,
                label=label,
                label_position_m=centre + np.array([0.0, 0.0, 0.5 * spec.height_m + 0.02]),
                status=v.status,
                visible=v.status != "cleared" and v.remaining > 0,
            )
        )
    return tuple(out)


def alignment_line(
    belief: FloatArray,
    names: Sequence[str],
    grasps: Sequence[str],
    grasp_pos_m: FloatArray,
    views: Sequence[ObjectView],
    pad_hover_m: float = 0.01,
) -> AlignmentLine | None:
    """The line from the most likely grasp frame to its target on the most likely object.

    The target is ``riso_control.intent.grasp_targets`` for that object, the same the controller
    pulls toward, so the line's length is the distance the robot still wants to cover.
    """
    if belief.size == 0:
        return None
    o, g = divmod(int(belief.argmax()), belief.shape[1])
    name = names[o]
    view = next((v for v in views if v.name == name), None)
    if view is None or g >= grasp_pos_m.shape[0]:
        return None
    kinds = tuple(GRASP_KINDS[GRASP_NAMES.index(n)] if n in GRASP_NAMES else "soft"
                  for n in grasps)  # fmt: skip
    targets = intent.grasp_targets(
        np.asarray(view.centre_m, dtype=np.float64)[np.newaxis],
        np.array([view.height_m]),
        kinds,
        pad_hover_m=pad_hover_m,
    )
    return AlignmentLine(name, grasps[g], float(belief[o, g]), grasp_pos_m[g].copy(), targets[0, g])


def build_scene(
    tick: TickLike,
    views: Sequence[ObjectView],
    catalog: Mapping[str, ObjectSpec],
    config: SceneConfig = SceneConfig(),
) -> Scene:
    """Everything drawn for one tick.

    Args:
        tick: the tick's record (live ``TickRecord`` or a replayed state).
        views: every object as the loop (or the replay) reports it; held objects' centres
            already follow the gripper.
        catalog: object specs by name, for their sizes.
        config: geometry and display settings.
    """
    q = np.asarray(tick.q_rad, dtype=np.float64)
    links, joints = arm_segments(q)
    tcp = kinematics.tcp_pose(q)
    width = float(tick.gripper_width_m)
    hand, fingers, pads = gripper_parts(tcp, width, float(tick.pressure_psi), config)
    belief = np.asarray(tick.belief, dtype=np.float64)
    names = tuple(tick.objects)
    probs = marginals(belief, names)
    objects = object_shapes(views, catalog, probs)
    grasp_pos = kinematics.grasp_frame_positions(tcp, width, config.pads)
    start = tcp[:3, 3].copy()
    arrows = tuple(
        Arrow(
            key,
            start,
            np.asarray(vec, dtype=np.float64).copy(),
            config.arrow_scale_s,
            ARROW_COLORS[key],
        )
        for key, vec in (("a_h", tick.a_h), ("a_r", tick.a_r), ("a", tick.a))
    )
    pad = config.pad
    gauges = (
        Gauge("alpha", float(tick.alpha), 0.0, 1.0, ""),
        Gauge("force_n", float(tick.force_n), 0.0, config.hand.max_force_n, "N"),
        Gauge(
            "pressure_psi",
            float(tick.pressure_psi),
            pad.pressure_min_psi,
            pad.pressure_max_psi,
            "psi",
        ),
    )
    return Scene(
        links=links,
        joints=joints,
        hand=hand,
        fingers=fingers,
        pads=pads,
        objects=objects,
        arrows=arrows,
        alignment=alignment_line(
            belief, names, tuple(tick.grasps), grasp_pos, views, config.pad_hover_m
        ),
        gauges=gauges,
        belief=BeliefTable(names, tuple(tick.grasps), belief),
        tcp_m=start,
    )


# --- replay -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReplayState:
    """One recorded tick, shaped like a ``TickRecord`` for :func:`build_scene`."""

    t_s: float
    q_rad: FloatArray
    a_h: FloatArray
    a_r: FloatArray
    a: FloatArray
    alpha: float
    belief: FloatArray
    objects: tuple[str, ...]
    grasps: tuple[str, ...]
    force_n: float
    pressure_psi: float
    gripper_width_m: float
    trial_index: int | None


@dataclass(frozen=True)
class PlacedObject:
    """An object of a run's layout: where it started (base frame) and its catalog size."""

    name: str
    grasp: str
    x_m: float
    y_m: float
    yaw_rad: float
    height_m: float


@dataclass(frozen=True)
class RecordedEvent:
    """A world event of a run (``lifted``, ``landed``, ``slipped``), t_s since the run start."""

    t_s: float
    kind: str
    object: str
    grasp: str = ""
    where: str = ""


@dataclass(frozen=True)
class RecordedTrial:
    index: int
    object: str
    started_t_s: float
    ended_t_s: float | None
    success: bool | None


@dataclass
class RecordedRun:
    """A finished run's samples as arrays (one row per tick) plus its layout, events and trials.

    Shapes: ``t_s`` (T,), ``q_rad`` (T, 7), ``a_h``/``a_r``/``a`` (T, 3), the scalars (T,),
    ``trial_index`` (T,) with −1 for "no trial", ``belief`` a list of T arrays (N_t, G).
    """

    run_id: int
    t_s: FloatArray
    q_rad: FloatArray
    a_h: FloatArray
    a_r: FloatArray
    a: FloatArray
    alpha: FloatArray
    force_n: FloatArray
    pressure_psi: FloatArray
    gripper_width_m: FloatArray
    trial_index: npt.NDArray[np.int64]
    belief: list[FloatArray]
    layout: tuple[PlacedObject, ...]
    events: tuple[RecordedEvent, ...] = ()
    trials: tuple[RecordedTrial, ...] = ()
    grasps: tuple[str, ...] = GRASP_NAMES
    pads: kinematics.PadGeometry = field(default_factory=kinematics.PadGeometry)

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def index_at(self, t_s: float) -> int:
        """The last tick at or before ``t_s`` (clamped to the run)."""
        i = int(np.searchsorted(self.t_s, t_s, side="right")) - 1
        return min(max(i, 0), len(self) - 1)

    def trial_start_index(self, trial: int) -> int | None:
        """The first tick of trial ``trial`` (by the samples' trial index), or None."""
        hits = np.flatnonzero(self.trial_index == trial)
        return int(hits[0]) if hits.size else None

    def _grasp_positions(self, i: int) -> FloatArray:
        tcp = kinematics.tcp_pose(self.q_rad[i])
        return kinematics.grasp_frame_positions(tcp, float(self.gripper_width_m[i]), self.pads)

    def objects_at(self, i: int) -> tuple[ObjectView, ...]:
        """Every object at tick ``i``, replayed from the layout and the events.

        A ``lifted`` object rides with the grasp frame that lifted it, at the offset it had when
        it was lifted; ``landed`` puts it down where it was let go (in the bin or on the table);
        a failed trial's object is cleared at the trial's end, as the station does.
        """
        t = float(self.t_s[i])
        state: dict[str, tuple[str, FloatArray, int, FloatArray]] = {}
        for p in self.layout:
            centre = np.array([p.x_m, p.y_m, 0.5 * p.height_m])
            state[p.name] = ("table", centre, -1, np.zeros(3))
        heights = {p.name: p.height_m for p in self.layout}
        changes: list[tuple[float, int, str, str, str, str]] = []
        for ev in self.events:
            changes.append((ev.t_s, 0, ev.kind, ev.object, ev.grasp, ev.where))
        for tr in self.trials:
            if tr.ended_t_s is not None and tr.success is False and tr.object:
                changes.append((tr.ended_t_s, 1, "cleared", tr.object, "", ""))
        changes.sort(key=lambda c: (c[0], c[1]))
        for when, _, kind, name, grasp, where in changes:
            if when > t or name not in state:
                continue
            status, centre, held_by, offset = state[name]
            j = self.index_at(when)
            if kind == "lifted":
                g = self.grasps.index(grasp) if grasp in self.grasps else 0
                offset = centre - self._grasp_positions(j)[g]
                state[name] = ("held", centre, g, offset)
            elif kind in ("landed", "slipped"):
                if held_by >= 0:
                    centre = self._grasp_positions(j)[held_by] + offset
                # Objects come to rest on the floor (table top or bin floor, both at z = 0).
                centre = np.array([centre[0], centre[1], 0.5 * heights[name]])
                status = "in_bin" if where == "bin" else "table"
                if kind == "slipped" and not where:
                    status = "table"
                state[name] = (status, centre, -1, np.zeros(3))
            elif kind == "cleared":
                state[name] = ("cleared", centre, -1, np.zeros(3))
        out = []
        grasp_now: FloatArray | None = None
        for p in self.layout:
            status, centre, held_by, offset = state[p.name]
            if status == "held":
                if grasp_now is None:
                    grasp_now = self._grasp_positions(i)
                centre = grasp_now[held_by] + offset
            out.append(
                ObjectView(
                    name=p.name,
                    grasp=p.grasp,
                    centre_m=centre,
                    height_m=p.height_m,
                    yaw_rad=p.yaw_rad,
                    status=status,
                    remaining=0 if status == "cleared" else 1,
                )
            )
        return tuple(out)

    def state_at(self, i: int) -> ReplayState:
        """Tick ``i`` as a ``TickRecord``-like state.

        The belief's rows are the objects on the table at that tick in layout order (the
        controller's order); if the recorded row count disagrees, generic labels stand in.
        """
        belief = self.belief[i]
        on_table = tuple(v.name for v in self.objects_at(i) if v.status == "table")
        names = on_table if len(on_table) == belief.shape[0] else tuple(
            f"object {k + 1}" for k in range(belief.shape[0])
        )  # fmt: skip
        trial = int(self.trial_index[i])
        return ReplayState(
            t_s=float(self.t_s[i]),
            q_rad=self.q_rad[i],
            a_h=self.a_h[i],
            a_r=self.a_r[i],
            a=self.a[i],
            alpha=float(self.alpha[i]),
            belief=belief,
            objects=names,
            grasps=self.grasps,
            force_n=float(self.force_n[i]),
            pressure_psi=float(self.pressure_psi[i]),
            gripper_width_m=float(self.gripper_width_m[i]),
            trial_index=trial if trial >= 0 else None,
        )


@dataclass
class ReplayClock:
    """Where a replay is on its timeline: play/pause, speed, scrub, jump to a trial.

    Pure bookkeeping, advanced by the viewer's writer thread with the wall time between frames.
    """

    run: RecordedRun
    playing: bool = False
    speed: float = 1.0
    t_s: float = 0.0

    def __post_init__(self) -> None:
        self.t_s = float(self.run.t_s[0]) if len(self.run) else 0.0

    @property
    def index(self) -> int:
        return self.run.index_at(self.t_s)

    @property
    def duration_s(self) -> float:
        return float(self.run.t_s[-1]) if len(self.run) else 0.0

    def advance(self, wall_dt_s: float) -> None:
        """Move on by ``wall_dt_s`` × speed while playing; stop at the end."""
        if not self.playing:
            return
        self.t_s = min(self.t_s + wall_dt_s * self.speed, self.duration_s)
        if self.t_s >= self.duration_s:
            self.playing = False

    def seek(self, t_s: float) -> None:
        self.t_s = min(max(t_s, float(self.run.t_s[0])), self.duration_s)

    def jump_to_trial(self, trial: int) -> bool:
        """Seek to the first tick of a trial; False when the run has no such trial."""
        i = self.run.trial_start_index(trial)
        if i is None:
            return False
        self.t_s = float(self.run.t_s[i])
        return True


def trial_indices(run: RecordedRun) -> list[int]:
    """The trial numbers that occur in a run's samples, ascending."""
    return sorted({int(k) for k in np.unique(run.trial_index) if k >= 0})
