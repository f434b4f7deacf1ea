"""What the 3D view draws, computed without viser: a pure model of the scene for one tick.

The viewer (``server.viewer.app``) turns these dataclasses into viser scene nodes; everything that
decides *what* is drawn (link poses, finger gap, pad colours, object tints, belief, alignment,
arrows) lives here so that it is unit-tested without a browser. Every position is in the robot
base frame [m]; orientations are unit quaternions ``(w, x, y, z)``; colours are RGB 0-255.

A replay (:mod:`server.viewer.replay`) rebuilds each tick's ``TickRecord`` and object views from a
recorded run, so that it is drawn by exactly the same code as the live view.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from riso_control import intent, kinematics
from riso_control.catalog import ObjectSpec
from riso_control.controller import GRASP_KINDS, GRASP_NAMES, ControllerConfig, TickRecord
from riso_control.physics import HandParams, PadParams
from riso_control.records import ObjectView
from riso_control.scene import SceneGeometry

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
    #: Whether its label is drawn (only the few most likely objects, never two overlapping).
    show_label: bool = True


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


# Read from an instance: the compiled ControllerConfig (riso_control/_native.py) has no class-level
# field defaults.
_DEFAULT_PAD_HOVER_M: float = ControllerConfig().pad_hover_m


@dataclass(frozen=True)
class SceneConfig:
    """Display settings and the geometry the drawing follows (the simulator's defaults)."""

    geometry: SceneGeometry = SceneGeometry()
    hand: HandParams = HandParams()
    pad: PadParams = PadParams()
    pads: kinematics.PadGeometry = kinematics.PadGeometry()
    #: Where a pad's target is drawn above the object's top face [m] when the frame does not
    #: say (:func:`build_scene`'s ``pad_hover_m``): the controller's own default (0, contact:
    #: the paper variant the shipped protocol's Shared condition runs).
    pad_hover_m: float = _DEFAULT_PAD_HOVER_M
    #: Arrows show the action's velocity [m/s] as the distance covered in this time [s].
    arrow_scale_s: float = 1.0
    #: Labels drawn at most (ours: three names are what an operator reads at a glance).
    max_labels: int = 3
    #: Two labels closer than this on the table are one too many (ours: a label at the
    #: viewer's font scale is about 10 cm wide at the operator camera's distance).
    label_separation_m: float = 0.12


# --- small geometry helpers ---------------------------------------------------------------------
def _wxyz(rotation: Rotation) -> FloatArray:
    """A rotation's unit quaternions (w, x, y, z), w ≥ 0: one sign for one rotation, so that
    "did it change" comparisons between frames are meaningful. Shape (4,) or (N, 4)."""
    q: FloatArray = rotation.as_quat(scalar_first=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_from_matrix(r: FloatArray) -> FloatArray:
    """Unit quaternion (w, x, y, z), w ≥ 0, of a rotation matrix: shape (3, 3) → (4,), or a
    stack (N, 3, 3) → (N, 4) in one call (scipy's per-call cost is most of the work)."""
    return _wxyz(Rotation.from_matrix(r))


def matrix_from_quat(wxyz: FloatArray) -> FloatArray:
    """The rotation matrix (3, 3) of a unit quaternion (w, x, y, z)."""
    m: FloatArray = Rotation.from_quat(wxyz, scalar_first=True).as_matrix()
    return m


#: How close to -z a direction may come before the shortest rotation onto it is taken as a
#: half turn about x (about any axis in the xy plane is as short; x is the fixed choice).
_ANTIPARALLEL = 1e-9


def quat_z_to(direction: FloatArray) -> FloatArray:
    """Quaternion (w, x, y, z) of the shortest rotation taking +z onto ``direction``."""
    n = float(np.linalg.norm(direction))
    if n < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    d = direction / n
    if 1.0 + d[2] < _ANTIPARALLEL:
        return np.array([0.0, 1.0, 0.0, 0.0])
    # About z × d, by the angle between them.
    axis = np.array([-d[1], d[0], 0.0])
    sin = float(np.linalg.norm(axis))
    if sin < 1e-15:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return _wxyz(Rotation.from_rotvec(axis / sin * math.atan2(sin, d[2])))


def quat_yaw(yaw_rad: float | FloatArray) -> FloatArray:
    """Quaternion (w, x, y, z) = (cos ψ/2, 0, 0, sin ψ/2) of a rotation by ψ about +z (w < 0
    past a half turn: one yaw, one quaternion). A float gives (4,); an array (N,) gives (N, 4)."""
    angles = np.asarray(yaw_rad, dtype=np.float64)
    q: FloatArray = Rotation.from_rotvec(
        angles[..., np.newaxis] * np.array([0.0, 0.0, 1.0])
    ).as_quat(scalar_first=True)
    return q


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
    # Every yaw in one call: scipy's per-call cost would otherwise be most of the frame.
    wxyz_all = quat_yaw(np.array([v.yaw_rad for v in views], dtype=np.float64))
    for v, wxyz in zip(views, wxyz_all, strict=True):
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
                wxyz=wxyz,
                color=object_tint(p) if on_table else OBJECT_COLD,
                probability=p,
                label=label,
                label_position_m=centre + np.array([0.0, 0.0, 0.5 * spec.height_m + 0.02]),
                status=v.status,
                visible=v.status != "cleared" and v.remaining > 0,
            )
        )
    return tuple(out)


#: A label already shown counts this much more probable when labels are chosen, so that two
#: nearly equal objects do not swap labels every frame (ours: 2 points of probability).
LABEL_HYSTERESIS = 0.02


def choose_labels(
    objects: Sequence[ObjectShape],
    max_labels: int = 3,
    separation_m: float = 0.12,
    keep: frozenset[str] = frozenset(),
) -> tuple[ObjectShape, ...]:
    """Keep the labels of the few most likely visible objects, none closer than ``separation_m``.

    Greedy by probability (the held object first: it is what the operator is working on): an
    object whose label would sit within ``separation_m`` (horizontal distance, base frame) of a
    label already kept loses its label, so that no two labels overlap however the belief moves.
    Objects with no belief mass (p < 1 %) get no label unless held. ``keep`` names the labels
    shown last frame; they win near-ties (:data:`LABEL_HYSTERESIS`).
    """

    def rank(i: int) -> tuple[bool, float, str]:
        o = objects[i]
        bonus = LABEL_HYSTERESIS if o.name in keep else 0.0
        return (o.status != "held", -(o.probability + bonus), o.name)

    order = sorted(range(len(objects)), key=rank)
    kept: list[FloatArray] = []
    show = [False] * len(objects)
    for i in order:
        obj = objects[i]
        if len(kept) >= max_labels:
            break
        if not obj.visible or (obj.status != "held" and obj.probability < 0.01):
            continue
        xy = obj.label_position_m[:2]
        if any(float(np.linalg.norm(xy - other)) < separation_m for other in kept):
            continue
        kept.append(xy)
        show[i] = True
    return tuple(
        obj if obj.show_label == s else replace(obj, show_label=s)
        for obj, s in zip(objects, show, strict=True)
    )


@dataclass(frozen=True)
class CameraPose:
    """Where a camera stands and what it looks at (base frame, metres)."""

    position_m: FloatArray
    look_at_m: FloatArray


#: The operator camera's viewing direction, from the target toward the camera: from the front
#: left of the table and above, the side a participant facing the robot sees (ours).
OPERATOR_VIEW_DIR = np.array([1.0, 0.75, 0.75]) / np.linalg.norm([1.0, 0.75, 0.75])


def operator_camera(
    tcp_m: FloatArray, target_m: FloatArray | None, *, top_down: bool = False
) -> CameraPose:
    """A camera that frames the gripper and its inferred target.

    It looks at the middle of the two and stands back far enough to keep both in a 50° view
    with a margin, never closer than 0.6 m (the hand alone fills the view then) nor further
    than 2.2 m (the whole table). ``top_down`` looks straight down from above the same point.
    """
    tcp = np.asarray(tcp_m, dtype=np.float64)
    target = tcp if target_m is None else np.asarray(target_m, dtype=np.float64)
    look_at = 0.5 * (tcp + target)
    spread_m = float(np.linalg.norm(tcp - target))
    distance_m = min(max(0.6, 0.45 + 1.6 * spread_m), 2.2)
    if top_down:
        # A hair off vertical so that the orbit controls keep a defined "up" (toward +x).
        position = look_at + np.array([-0.02, 0.0, distance_m + 0.2])
    else:
        position = look_at + distance_m * OPERATOR_VIEW_DIR
    return CameraPose(position, look_at)


def alignment_line(
    belief: FloatArray,
    names: Sequence[str],
    grasps: Sequence[str],
    grasp_pos_m: FloatArray,
    views: Sequence[ObjectView],
    pad_hover_m: float = _DEFAULT_PAD_HOVER_M,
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
    tick: TickRecord,
    views: Sequence[ObjectView],
    catalog: Mapping[str, ObjectSpec],
    config: SceneConfig = SceneConfig(),
    *,
    pad_hover_m: float | None = None,
) -> Scene:
    """Everything drawn for one tick.

    Args:
        tick: the tick's record (live, or rebuilt by a replay from its sample).
        views: every object as the loop (or the replay) reports it; held objects' centres
            already follow the gripper.
        catalog: object specs by name, for their sizes.
        config: geometry and display settings.
        pad_hover_m: how far above an object's top the controller that ran this tick aims a
            pad [m] (its ``ControllerConfig.pad_hover_m``: 0 for the paper's Shared mode, 1 cm
            for the conservative variant), so that the alignment line ends where that robot
            aimed; default ``config.pad_hover_m``.
    """
    hover_m = config.pad_hover_m if pad_hover_m is None else pad_hover_m
    q = np.asarray(tick.q_rad, dtype=np.float64)
    links, joints = arm_segments(q)
    tcp = kinematics.tcp_pose(q)
    width = float(tick.gripper_width_m)
    hand, fingers, pads = gripper_parts(tcp, width, float(tick.pressure_psi), config)
    belief = np.asarray(tick.belief, dtype=np.float64)
    names = tuple(tick.objects)
    probs = marginals(belief, names)
    objects = choose_labels(
        object_shapes(views, catalog, probs), config.max_labels, config.label_separation_m
    )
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
        alignment=alignment_line(belief, names, tuple(tick.grasps), grasp_pos, views, hover_m),
        gauges=gauges,
        belief=BeliefTable(names, tuple(tick.grasps), belief),
        tcp_m=start,
    )
