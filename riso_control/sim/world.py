"""The embedded simulator: a kinematic Panda with the RISO gripper, a table, the objects and a bin.

Fixed step (default 100 Hz), deterministic for a seed. It reports what the hardware would:
joint state, gripper width and force, pad pressure and an external-wrench estimate from contact.
Whether a grasp succeeds is decided by ``riso_control.physics`` from the alignment, contact
area, preload, pressure and load, never by a probability.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from riso_control import kinematics, physics
from riso_control.catalog import ObjectSpec
from riso_control.records import ObjectView, RobotCommand, RobotState, WorldEvent

log = logging.getLogger(__name__)
FloatArray = npt.NDArray[np.float64]

Status = Literal["table", "held", "in_bin", "dropped", "cleared"]


@dataclass(frozen=True)
class Box2:
    """An axis-aligned rectangle in the table plane, base frame [m]."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    def contains(self, x: float, y: float) -> bool:
        return self.x_min <= x <= self.x_max and self.y_min <= y <= self.y_max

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


@dataclass(frozen=True)
class Placement:
    name: str
    x_m: float
    y_m: float
    yaw_rad: float


@dataclass(frozen=True)
class SimConfig:
    dt_s: float = 0.01
    hand: physics.HandParams = physics.HandParams()
    pad: physics.PadParams = physics.PadParams()
    pads: kinematics.PadGeometry = kinematics.PadGeometry()
    scene: SceneGeometry = SceneGeometry()
    q_start_rad: tuple[float, ...] = tuple(kinematics.Q_HOME_RAD)
    #: Stiffness of the fingertips and of the hand's frame against rigid things [N/m].
    rigid_contact_npm: float = 5000.0
    #: How much less a pad's membrane conforms when it was already stiffened by vacuum before
    #: it touched the object: the reason operators preload first and switch after.
    pre_vacuum_seal_factor: float = 0.4


@dataclass
class _Obj:
    spec: ObjectSpec
    x: float
    y: float
    z: float  # bottom of the object
    yaw: float
    status: Status = "table"
    remaining: int = 1
    pile_radius_m: float = 0.0
    # While held: which grasp frame (0 rigid, 1.. pads) and the offset from it to the centre.
    held_by: int = -1
    held_items: int = 0
    offset: FloatArray = field(default_factory=lambda: np.zeros(3))
    delivered: int = 0
    vz: float = 0.0
    falling: bool = False
    # The seal a pad holds the object with, and the peeling factor of its off-centre load.
    seal_m2: float = 0.0
    peel: float = 1.0
    # Where a pile's heap lies while a pad carries part of it away.
    heap_x: float = 0.0
    heap_y: float = 0.0

    @property
    def top_z(self) -> float:
        return self.z + self.spec.height_m


@dataclass
class _PadContact:
    """The seal a pad is forming on one object while it touches it."""

    obj: int = -1
    sealed_m2: float = 0.0
    centroid_offset_m: float = 0.0
    touched_under_vacuum: bool = False
    # The overlap only changes when the pad slides: keep it until it has moved 0.2 mm.
    geometry_at: tuple[float, float] = (math.inf, math.inf)
    overlap_m2: float = 0.0
    overlap_centroid_m: float = 0.0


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


class Simulator:
    """Kinematic Panda + RISO gripper + objects. Step it with ``apply(cmd)`` then ``step()``."""

    GRASP_NAMES: tuple[str, ...] = ("rigid", "soft_1", "soft_2")

    def __init__(
        self,
        specs: tuple[ObjectSpec, ...],
        layout: list[Placement],
        config: SimConfig = SimConfig(),
    ) -> None:
        by_name = {s.name: s for s in specs}
        self.config = config
        self.t_s = 0.0
        self.q = np.array(config.q_start_rad, dtype=np.float64)
        self.dq = np.zeros(7)
        self.width_m = config.hand.max_width_m
        self.grip_force_n = 0.0
        self.pressure_psi = 0.0
        self._cmd = RobotCommand(np.zeros(7), 0.0, 0.0, "hold")
        self._finger_mode: Literal["open", "close"] = "open"
        self._rigid_obj = -1
        self._pads = [_PadContact() for _ in range(config.pads.count)]
        self._contact_force_n = 0.0
        self._prev_grasp_z = np.zeros(1 + config.pads.count)
        self._vz_prev = np.zeros(1 + config.pads.count)
        self.objects: list[_Obj] = []
        for p in layout:
            if p.name not in by_name:
                raise ValueError(f"layout names {p.name!r}, which is not in the catalog")
            spec = by_name[p.name]
            obj = _Obj(spec, p.x_m, p.y_m, config.scene.table_z_m, p.yaw_rad)
            if spec.is_pile:
                obj.remaining = spec.item_count
                obj.pile_radius_m = 0.5 * spec.diameter_m
            self.objects.append(obj)
        self._index = {o.spec.name: i for i, o in enumerate(self.objects)}
        self._kin_key: tuple[bytes, float] = (b"", -1.0)
        self._contacts_key: tuple[bytes, float] | None = None
        self._jac: FloatArray | None = None
        self._frames = np.zeros((8, 4, 4))
        self._table_dirty = True
        self._pad_touch_cache: list[tuple[int, float, FloatArray]] = []
        self._tip_depth = np.zeros(2)
        self._update_kinematics()
        self._query_contacts()

    # --- what the hardware would report --------------------------------------------------------
    def state(self) -> RobotState:
        wrench = np.zeros(6)
        wrench[2] = self._contact_force_n - self._held_weight_n()
        return RobotState(
            t_s=self.t_s,
            q_rad=self.q.copy(),
            dq_radps=self.dq.copy(),
            gripper_width_m=self.width_m,
            grip_force_n=self.grip_force_n if self._rigid_obj >= 0 else 0.0,
            pressure_psi=self.pressure_psi,
            wrench_ext=wrench,
            grasped=self._rigid_obj >= 0,
            tcp_pose=self._tcp,
            tcp_jacobian=self._jacobian(),
        )

    def object_views(self) -> list[ObjectView]:
        return [
            ObjectView(
                name=o.spec.name,
                grasp=o.spec.grasp,
                centre_m=np.array([o.x, o.y, o.z + 0.5 * o.spec.height_m]),
                height_m=o.spec.height_m,
                yaw_rad=o.yaw,
                status=o.status,
                remaining=o.remaining if o.spec.is_pile else (1 if o.status == "table" else 0),
            )
            for o in self.objects
        ]

    def _jacobian(self) -> FloatArray:
        """The TCP Jacobian for the state report, computed once per pose when asked for.

        Like libfranka's model, which computes it on request rather than in the robot's own
        control cycle.
        """
        if self._jac is None:
            self._jac = kinematics.tcp_jacobian_from_frames(self._frames, self._tcp)
        return self._jac

    def status_of(self, name: str) -> str | None:
        """The status of one object by name (cheaper than building every view)."""
        i = self._index.get(name)
        return None if i is None else self.objects[i].status

    @property
    def tcp(self) -> FloatArray:
        return self._tcp

    @property
    def grasp_positions(self) -> FloatArray:
        return self._grasp_pos

    # --- stepping ------------------------------------------------------------------------------
    def apply(self, cmd: RobotCommand) -> None:
        """Take the command for the next step(s). A non-finite command is refused whole."""
        if cmd.dq_radps.shape != (7,) or not np.all(np.isfinite(cmd.dq_radps)):
            raise ValueError("joint velocity command must be 7 finite numbers")
        if not (math.isfinite(cmd.grip_force_n) and math.isfinite(cmd.pressure_setpoint_psi)):
            raise ValueError("grip force and pressure setpoint must be finite")
        self._cmd = cmd

    def clear_object(self, name: str) -> None:
        """The experimenter takes an object off the table (after a failed or finished trial)."""
        for o in self.objects:
            if o.spec.name == name and o.status in ("table", "dropped", "in_bin"):
                o.status = "cleared"
                self._table_dirty = True

    def step(self) -> list[WorldEvent]:
        cfg = self.config
        dt = cfg.dt_s
        cmd = self._cmd
        events: list[WorldEvent] = []
        # Arm: perfect velocity tracking within the joint limits.
        dq = np.minimum(np.maximum(cmd.dq_radps, -kinematics.DQ_MAX_RADPS), kinematics.DQ_MAX_RADPS)
        q_next = np.minimum(
            np.maximum(self.q + dq * dt, kinematics.Q_MIN_RAD), kinematics.Q_MAX_RAD
        )
        self.dq = (q_next - self.q) / dt
        self.q = q_next
        self.t_s += dt
        self._update_kinematics()
        # Pads: first-order pressure response to the regulator.
        self.pressure_psi = physics.pressure_step(
            self.pressure_psi, cmd.pressure_setpoint_psi, dt, cfg.pad
        )
        self.grip_force_n = min(max(cmd.grip_force_n, 0.0), cfg.hand.max_force_n)
        self._query_contacts()
        self._step_fingers(cmd, dt, events)
        self._step_pads(events)
        self._step_held(events)
        self._step_falling(dt, events)
        if events or self._table_dirty:
            self._table_dirty = True
            self._query_contacts()
        self._contact_force_n = self._contact_force()
        return events

    # --- internals -----------------------------------------------------------------------------
    def _update_kinematics(self) -> None:
        # Arm and fingers at rest (waiting, pressing a bumper): the frames have not moved.
        key = (self.q.tobytes(), self.width_m)
        if key != self._kin_key:
            self._kin_key = key
            self._frames, self._tcp = kinematics.tcp_frames(self.q)
            self._jac = None
            self._grasp_pos = kinematics.grasp_frame_positions(
                self._tcp, self.width_m, self.config.pads
            )
        vz = (self._grasp_pos[:, 2] - self._prev_grasp_z) / self.config.dt_s
        self._accel_z = (vz - self._vz_prev) / self.config.dt_s
        self._vz_prev = vz
        self._prev_grasp_z = self._grasp_pos[:, 2].copy()

    def _held_weight_n(self) -> float:
        return sum(
            (o.spec.item_mass_kg * o.held_items if o.spec.is_pile else o.spec.mass_kg)
            * physics.G_MPS2
            for o in self.objects
            if o.status == "held"
        )

    def _finger_axis_angle(self) -> float:
        y = self._tcp[:3, 1]
        return math.atan2(y[1], y[0])

    def _between_fingers(self, o: _Obj) -> bool:
        """Is the object where closing fingers would take it: straddled and reached?"""
        if o.status != "table":
            return False
        tcp = self._tcp[:3, 3]
        rel = np.array([o.x - tcp[0], o.y - tcp[1]])
        y_axis = self._tcp[:2, 1] / max(float(np.linalg.norm(self._tcp[:2, 1])), 1e-9)
        x_axis = np.array([-y_axis[1], y_axis[0]])
        along = float(rel @ y_axis)
        across = float(rel @ x_axis)
        extent = o.spec.extent_along_m(self._finger_axis_angle(), o.yaw)
        across_extent = o.spec.extent_along_m(self._finger_axis_angle() + math.pi / 2, o.yaw)
        hand = self.config.hand
        # A fingertip landing on a rounded shoulder slides off it and pushes the object toward
        # the other finger (self-centring); a box's square edge allows much less of that.
        centring = 0.006 if o.spec.shape in ("cylinder", "ring") else 0.002
        fits = extent <= self.width_m and abs(along) <= 0.5 * (self.width_m - extent) + centring
        overlap_across = abs(across) <= 0.5 * (across_extent + hand.finger_width_m) - 0.004
        # Fingertips must be below the top and above the table (a little height to squeeze).
        reached = o.z + 0.004 <= tcp[2] <= o.top_z - 0.005
        return fits and overlap_across and reached

    def _step_fingers(self, cmd: RobotCommand, dt: float, events: list[WorldEvent]) -> None:
        hand = self.config.hand
        if cmd.finger in ("open", "close"):
            self._finger_mode = cmd.finger
        if self._finger_mode == "open":
            if self._rigid_obj >= 0:
                self._release(self._rigid_obj, events, "opened")
            self.width_m = min(hand.max_width_m, self.width_m + hand.speed_mps * dt)
            return
        if self._rigid_obj >= 0 or self.width_m <= 0.0:
            return
        # Closing: find what the fingers will meet.
        candidates = [i for i, o in enumerate(self.objects) if self._between_fingers(o)]
        new_width = max(0.0, self.width_m - hand.speed_mps * dt)
        for i in candidates:
            o = self.objects[i]
            extent = o.spec.extent_along_m(self._finger_axis_angle(), o.yaw)
            if new_width <= extent:
                new_width = extent
                self._rigid_obj = i
                self._grasp_rigid(i)
                break
        self.width_m = new_width

    def _grasp_rigid(self, i: int) -> None:
        o = self.objects[i]
        o.held_by = 0
        o.offset = np.array([o.x, o.y, o.z]) - self._grasp_pos[0]

    def _lift_check_rigid(self, events: list[WorldEvent]) -> None:
        i = self._rigid_obj
        o = self.objects[i]
        if o.status == "table" and self._grasp_pos[0, 2] + o.offset[2] > o.z + 0.002:
            friction = physics.SURFACE_FRICTION[o.spec.surface]
            if physics.rigid_grasp_holds(self.grip_force_n, o.spec.mass_kg, friction):
                o.status = "held"
                events.append(WorldEvent(self.t_s, "lifted", o.spec.name, "rigid"))
            else:
                # The fingers slide up the object: it stays where it is.
                o.offset[2] = o.z - self._grasp_pos[0, 2]

    def _refresh_table_arrays(self) -> None:
        """Cache the resting objects' footprints for the per-step contact queries:
        (object index, x, y, top z, footprint radius), plain floats."""
        self._table_list = [
            (i, o.x, o.y, o.top_z, o.spec.footprint_radius_m)
            for i, o in enumerate(self.objects)
            if o.status == "table" and not o.falling
        ]
        tops = [entry[3] for entry in self._table_list]
        self._max_top_z = max(tops, default=self.config.scene.table_z_m)
        self._table_dirty = False

    def _query_contacts(self) -> None:
        """For each fingertip and pad: the object it presses on and how deep.

        Plain Python over a handful of floats: with 15 objects and 4 contact points this is
        cheaper than numpy's per-call overhead, and most objects are dismissed by height alone.
        """
        if self._table_dirty:
            self._refresh_table_arrays()
            self._contacts_key = None
        elif self._contacts_key == self._kin_key:
            # Neither the hand nor anything on the table has moved since the last query.
            return
        self._contacts_key = self._kin_key
        cfg = self.config
        n_pads = cfg.pads.count
        table_z = cfg.scene.table_z_m
        gp = self._grasp_pos.tolist()
        tcp = gp[0]
        y_axis = self._tcp[:3, 1].tolist()
        half = 0.5 * self.width_m + 0.5 * cfg.hand.finger_width_m
        tips = [
            [tcp[i] + half * y_axis[i] for i in range(3)],
            [tcp[i] - half * y_axis[i] for i in range(3)],
        ]
        self._tip_depth = np.array([table_z - tips[0][2], table_z - tips[1][2]])
        self._pad_touch_cache = [(-1, 0.0, np.zeros(2))] * n_pads
        lowest = min(min(p[2] for p in gp), tips[0][2], tips[1][2])
        if lowest > self._max_top_z:
            # The whole hand is above everything: nothing touches (most of the time).
            return
        reach = cfg.pad.active_radius_m
        tip_depth = self._tip_depth.tolist()
        best = [(-1, -1.0, 0.0, 0.0)] * n_pads
        for i, ox, oy, top, r in self._table_list:
            if top < lowest:
                continue
            for t, tip in enumerate(tips):
                dx, dy = tip[0] - ox, tip[1] - oy
                if dx * dx + dy * dy <= r * r and top - tip[2] > tip_depth[t]:
                    tip_depth[t] = top - tip[2]
            for k in range(n_pads):
                pad = gp[1 + k]
                depth = top - pad[2]
                if depth < 0.0 or depth <= best[k][1]:
                    continue
                dx, dy = pad[0] - ox, pad[1] - oy
                if dx * dx + dy * dy <= (r + reach) ** 2:
                    best[k] = (i, depth, dx, dy)
        self._tip_depth = np.array(tip_depth)
        for k, (i, depth, dx, dy) in enumerate(best):
            if i >= 0:
                self._pad_touch_cache[k] = (i, depth, np.array([dx, dy]))

    def _pad_touch(self, k: int) -> tuple[int, float, FloatArray]:
        """The object pad k presses on: (index, compression [m], xy offset) or (-1, 0, ...)."""
        return self._pad_touch_cache[k]

    def _step_pads(self, events: list[WorldEvent]) -> None:
        pad = self.config.pad
        held_by = {o.held_by for o in self.objects if o.status == "held"}
        for k, contact in enumerate(self._pads):
            if 1 + k in held_by:
                continue
            i, compression, offset = self._pad_touch(k)
            if i >= 0:
                o = self.objects[i]
                if contact.obj != i:
                    contact.obj = i
                    contact.sealed_m2 = 0.0
                    contact.touched_under_vacuum = self.pressure_psi < pad.grip_threshold_psi
                preload = pad.stiffness_npm * min(compression, pad.thickness_m)
                ox, oy = float(offset[0]), float(offset[1])
                gx, gy = contact.geometry_at
                if math.hypot(ox - gx, oy - gy) > 2e-4:
                    pile_r = o.pile_radius_m if o.spec.is_pile else None
                    contact.overlap_m2, contact.overlap_centroid_m = physics.pad_contact_geometry(
                        o.spec, offset, o.yaw, pad, pile_radius_m=pile_r
                    )
                    contact.geometry_at = (ox, oy)
                sealed = physics.sealed_area_m2(contact.overlap_m2, preload, o.spec, pad)
                if contact.touched_under_vacuum:
                    sealed *= self.config.pre_vacuum_seal_factor
                if sealed > contact.sealed_m2:
                    contact.sealed_m2 = sealed
                    # Distance from the object's centre of mass to the centre of the seal.
                    contact.centroid_offset_m = contact.overlap_centroid_m
                continue
            if contact.obj >= 0:
                # The pad has left the object's top face: does it take the object along?
                self._pad_lift(k, contact, events)
                self._pads[k] = _PadContact()

    def _pad_lift(self, k: int, contact: _PadContact, events: list[WorldEvent]) -> None:
        o = self.objects[contact.obj]
        pad = self.config.pad
        if self.pressure_psi >= pad.grip_threshold_psi or contact.sealed_m2 <= 0.0:
            return
        accel = float(self._accel_z[1 + k])
        if o.spec.is_pile:
            items = physics.pile_items_lifted(
                o.spec, o.remaining, o.pile_radius_m, contact.sealed_m2, self.pressure_psi, pad
            )
            if items == 0:
                return
            o.remaining -= items
            o.held_items = items
        else:
            capacity = physics.force_capacity_n(
                contact.sealed_m2, self.pressure_psi, o.spec.surface, pad
            )
            r_contact = math.sqrt(contact.sealed_m2 / math.pi)
            peel = physics.peel_load_factor(contact.centroid_offset_m, r_contact)
            if not physics.soft_grasp_holds(capacity, o.spec.mass_kg, accel, peel):
                return
            o.held_items = 1
        o.status = "held"
        o.held_by = 1 + k
        o.offset = np.array([o.x, o.y, o.z]) - self._grasp_pos[1 + k]
        o.offset[2] = -o.spec.height_m
        o.seal_m2 = contact.sealed_m2
        o.peel = physics.peel_load_factor(
            contact.centroid_offset_m, math.sqrt(contact.sealed_m2 / math.pi)
        )
        o.heap_x, o.heap_y = o.x, o.y
        events.append(WorldEvent(self.t_s, "lifted", o.spec.name, f"soft_{k + 1}", o.held_items))

    def _step_held(self, events: list[WorldEvent]) -> None:
        if self._rigid_obj >= 0:
            self._lift_check_rigid(events)
        for i, o in enumerate(self.objects):
            if o.status == "held":
                pos = self._grasp_pos[o.held_by] + o.offset
                o.x, o.y, o.z = float(pos[0]), float(pos[1]), float(pos[2])
                accel = float(self._accel_z[o.held_by])
                if o.held_by == 0:
                    friction = physics.SURFACE_FRICTION[o.spec.surface]
                    if not physics.rigid_grasp_holds(
                        self.grip_force_n, o.spec.mass_kg, friction, accel
                    ):
                        self._release(i, events, "slipped")
                else:
                    self._check_pad_hold(i, o, accel, events)

    def _check_pad_hold(self, i: int, o: _Obj, accel: float, events: list[WorldEvent]) -> None:
        pad = self.config.pad
        seal = o.seal_m2
        if o.spec.is_pile:
            per_item = seal * 0.6 / max(o.held_items, 1)
            capacity = physics.force_capacity_n(per_item, self.pressure_psi, o.spec.surface, pad)
            holds = capacity >= o.spec.item_mass_kg * (physics.G_MPS2 + max(0.0, accel))
        else:
            capacity = physics.force_capacity_n(seal, self.pressure_psi, o.spec.surface, pad)
            peel = o.peel
            holds = physics.soft_grasp_holds(capacity, o.spec.mass_kg, accel, peel)
        if not holds:
            reason = "released" if self.pressure_psi > 0.0 else "slipped"
            self._release(i, events, reason)

    def _release(self, i: int, events: list[WorldEvent], reason: str) -> None:
        o = self.objects[i]
        grasp = "rigid" if o.held_by == 0 else f"soft_{o.held_by}"
        if i == self._rigid_obj:
            self._rigid_obj = -1
        if o.status != "held":
            o.held_by = -1
            return
        self._table_dirty = True
        o.status = "table"  # falling; _step_falling decides where it lands
        o.held_by = -1
        o.vz = 0.0
        o.falling = True
        if reason == "slipped":
            events.append(WorldEvent(self.t_s, "slipped", o.spec.name, grasp, o.held_items))

    def _step_falling(self, dt: float, events: list[WorldEvent]) -> None:
        scene = self.config.scene
        for o in self.objects:
            if not o.falling:
                continue
            in_bin = scene.bin.contains(o.x, o.y)
            floor = scene.table_z_m
            o.vz -= physics.G_MPS2 * dt
            o.z += o.vz * dt
            if o.z <= floor:
                o.z = floor
                o.falling = False
                where: Literal["bin", "table"] = "bin" if in_bin else "table"
                items = o.held_items
                if in_bin:
                    o.delivered += items
                    o.status = "in_bin"
                else:
                    o.status = "dropped"
                if o.spec.is_pile:
                    # What fell is scattered (or in the bin); the rest of the heap stays put.
                    o.held_items = 0
                    o.x, o.y = o.heap_x, o.heap_y
                events.append(WorldEvent(self.t_s, "landed", o.spec.name, "", items, where))

    def _contact_force(self) -> float:
        """Upward force [N] the table and objects exert on the fingertips and pads."""
        cfg = self.config
        stiff = cfg.rigid_contact_npm
        total = sum(stiff * d for d in self._tip_depth.tolist() if d > 0.0)
        table_z = cfg.scene.table_z_m
        foam_max = cfg.pad.thickness_m
        pad_z = self._grasp_pos[1:, 2].tolist()
        for k, z in enumerate(pad_z):
            depth = table_z - z
            i, compression, _ = self._pad_touch_cache[k]
            if i >= 0 and compression > depth:
                depth = compression
            if depth > 0.0:
                total += cfg.pad.stiffness_npm * min(depth, foam_max)
                total += stiff * max(0.0, depth - foam_max)
        return total
