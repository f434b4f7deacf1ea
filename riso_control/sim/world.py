"""The embedded simulator: a Panda with the RISO gripper, a table, the objects and a bin.

Fixed step (default 100 Hz), deterministic for a seed. It reports what the hardware would:
joint state, gripper width and force, pad pressure and an external-wrench estimate from contact.
Whether a grasp succeeds is decided by ``riso_control.physics`` from the alignment, contact
area, preload, pressure and load, never by a probability.

The arm is not a perfect position source. It tracks the commanded joint velocities (its
*reference*), but in contact the hand sits where the arm's Cartesian stiffness and the contact's
stiffness balance: pressing the reference below a surface produces a contact force, not a
penetration, and the force is limited (the reference winds no further than the force limit
allows, where the real arm would stop with a reflex). ``state()`` reports the actual hand
pose and the external wrench of that contact; ``q_rad`` is the reference. The compliance is
modelled along z only: horizontally the hand follows its reference.

The pads' membrane changes its contact as it deflates (``riso_control.physics``): its face draws
back (unloading a hand that holds still), it conforms over time at a rate set by its compliance,
what it has not yet locked lets go when the preload drops, and a locked seal that slides
horizontally beyond the foam's shear peels.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import ClassVar, Final, Literal

import numpy as np
import numpy.typing as npt

from riso_control import _native, kinematics, physics
from riso_control._floats import finite, joints7
from riso_control.catalog import ObjectSpec
from riso_control.records import ObjectStatus, ObjectView, RobotCommand, RobotState, WorldEvent
from riso_control.scene import Placement, SceneGeometry

log = logging.getLogger(__name__)
FloatArray = npt.NDArray[np.float64]
# The joint limits as floats, for the arm's step (seven floats in a loop cost less than five
# ufunc calls on (7,) arrays, and give the same numbers: min/max and the arithmetic are exact
# element by element).
_DQ_MAX_RADPS: Final[tuple[float, ...]] = tuple(kinematics.DQ_MAX_RADPS.tolist())
_Q_MIN_RAD: Final[tuple[float, ...]] = tuple(kinematics.Q_MIN_RAD.tolist())
_Q_MAX_RAD: Final[tuple[float, ...]] = tuple(kinematics.Q_MAX_RAD.tolist())
# A pad that touches nothing; its offset is never read, so every such entry can share it.
_NO_OFFSET = np.zeros(2)
_NO_OFFSET.flags.writeable = False
_NO_PAD_TOUCH: tuple[int, float, FloatArray] = (-1, 0.0, _NO_OFFSET)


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
    #: The arm's translational stiffness about its reference [N/m]: 3000 N/m is the Cartesian
    #: impedance libfranka's examples set (``setDefaultBehavior``, examples_common.cpp).
    arm_stiffness_npm: float = 3000.0
    #: The largest contact force the arm exerts [N]: 20 N is the Cartesian force collision
    #: threshold libfranka's examples set; the real arm would stop with a reflex there, the
    #: simulated one saturates (its reference winds no further).
    arm_force_limit_n: float = 20.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt_s) and self.dt_s > 0.0):
            raise ValueError(f"dt_s must be > 0, got {self.dt_s}")
        if not (math.isfinite(self.arm_stiffness_npm) and self.arm_stiffness_npm > 0.0):
            raise ValueError(f"arm_stiffness_npm must be > 0, got {self.arm_stiffness_npm}")
        if not (math.isfinite(self.arm_force_limit_n) and self.arm_force_limit_n > 0.0):
            raise ValueError(f"arm_force_limit_n must be > 0, got {self.arm_force_limit_n}")


@dataclass
class _Obj:
    spec: ObjectSpec
    x: float
    y: float
    z: float  # bottom of the object
    yaw: float
    status: ObjectStatus = "table"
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
    #: Share [0, 1] of the reachable flat area the membrane is on (``physics.engagement_step``).
    engagement: float = 0.0
    #: Where (pad minus object centre, xy [m]) the locked part of the seal sits: sliding further
    #: than the foam's shear tolerance from here peels it.
    anchor_xy: tuple[float, float] = (math.nan, math.nan)
    # The overlap only changes when the pad slides: keep it until it has moved 0.2 mm.
    geometry_at: tuple[float, float] = (math.inf, math.inf)
    overlap_m2: float = 0.0
    overlap_centroid_m: float = 0.0


def _edge_allowance_m(shape: str) -> float:
    """How far [m] a fingertip may land over an object's edge and still slide off it to the
    side: a rounded shoulder (cylinders, rings) guides it more than a box's square edge (ours)."""
    return 0.006 if shape in ("cylinder", "ring") else 0.002


class Simulator:
    """Kinematic Panda + RISO gripper + objects. Step it with ``apply(cmd)`` then ``step()``."""

    GRASP_NAMES: ClassVar[tuple[str, ...]] = ("rigid", "soft_1", "soft_2")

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
        # Objects the closing fingers have met between them: the first finger to touch pushes
        # such an object toward the other, so it stays caught however off-centre it was.
        self._closing_on: set[int] = set()
        self._pads = [_PadContact() for _ in range(config.pads.count)]
        self._contact_force_n = 0.0
        # How far the actual hand sits above its reference in z [m] (the arm's compliance).
        self._lift_m = 0.0
        # What the placed hand (_tcp, _grasp_pos) was made from: the reference pose and the lift.
        self._placed_from: tuple[FloatArray | None, float] = (None, 0.0)
        # Per grasp frame, plain floats (three numbers per step: cheaper than numpy's calls).
        self._prev_grasp_z = [0.0] * (1 + config.pads.count)
        self._vz_prev = [0.0] * (1 + config.pads.count)
        self._accel_z = [0.0] * (1 + config.pads.count)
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
        self._jac = np.zeros((6, 7))
        self._ref_tcp = np.eye(4)
        self._ref_grasp_pos = np.zeros((1 + config.pads.count, 3))
        self._table_dirty = True
        self._pad_touch_cache: list[tuple[int, float, FloatArray]] = []
        self._tip_depth = [0.0, 0.0]
        self._update_kinematics(track=False)
        self._query_contacts()
        self._settle_contact()
        self._track_vertical_motion()

    # --- what the hardware would report --------------------------------------------------------
    def state(self) -> RobotState:
        wrench = np.zeros(6)
        wrench[2] = self._contact_force_n - self._held_weight_n()
        return RobotState(
            t_s=self.t_s,
            # Shared, not copied: step() replaces q and dq, never writes into them (as the pose
            # and the Jacobian below).
            q_rad=self.q,
            dq_radps=self.dq,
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
        """The TCP Jacobian for the state report (libfranka's model gives it too), computed with
        the pose: every state report asks for it, and one compiled call for both costs less."""
        return self._jac

    def status_of(self, name: str) -> str | None:
        """The status of one object by name (cheaper than building every view)."""
        i = self._index.get(name)
        return None if i is None else self.objects[i].status

    @property
    def tcp(self) -> FloatArray:
        """The actual TCP pose, shape (4, 4), base frame (the reference plus the compliance)."""
        return self._tcp

    @property
    def contact_force_n(self) -> float:
        """The upward force [N] the table and objects exert on the hand (fingertips and pads)."""
        return self._contact_force_n

    def pad_seal_m2(self, k: int) -> float:
        """The area [m²] pad ``k`` (0-based) has sealed on the object it touches (0 if none)."""
        contact = self._pads[k]
        return contact.sealed_m2 if contact.obj >= 0 else 0.0

    @property
    def compliance_lift_m(self) -> float:
        """How far [m] the actual hand sits above the arm's reference, from contact."""
        return self._lift_m

    @property
    def grasp_positions(self) -> FloatArray:
        """The grasp frames' positions now, shape (1 + pads, 3) [m]. A step replaces the array
        and never writes into it, so a caller may keep it as this instant's view (read only)."""
        return self._grasp_pos

    # --- stepping ------------------------------------------------------------------------------
    def apply(self, cmd: RobotCommand) -> None:
        """Take the command for the next step(s). A non-finite command is refused whole."""
        # (One check per float: a fraction of np.isfinite(...).all()'s cost.)
        if cmd.dq_radps.shape != (7,) or not all(finite(v) for v in cmd.dq_radps.tolist()):
            raise ValueError("joint velocity command must be 7 finite numbers")
        if not (finite(cmd.grip_force_n) and finite(cmd.pressure_setpoint_psi)):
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
        # (Typed: .tolist() is Any to mypyc, which would box every float of the loop.)
        q: list[float] = self.q.tolist()
        dq_cmd: list[float] = cmd.dq_radps.tolist()
        q_next = [0.0] * 7
        dq_now = [0.0] * 7
        for j in range(7):
            dq_max = _DQ_MAX_RADPS[j]
            dq_j = min(max(dq_cmd[j], -dq_max), dq_max)
            q_j = min(max(q[j] + dq_j * dt, _Q_MIN_RAD[j]), _Q_MAX_RAD[j])
            q_next[j] = q_j
            dq_now[j] = (q_j - q[j]) / dt
        # New arrays every tick, never written in place: state() can hand them out uncopied.
        self.dq = joints7(dq_now)
        self.q = joints7(q_next)
        self.t_s += dt
        # Pads: first-order pressure response to the regulator.
        self.pressure_psi = physics.pressure_step(
            self.pressure_psi, cmd.pressure_setpoint_psi, dt, cfg.pad
        )
        self._update_kinematics(track=False)
        self._query_contacts()
        self._settle_contact()
        self._track_vertical_motion()
        self.grip_force_n = min(max(cmd.grip_force_n, 0.0), cfg.hand.max_force_n)
        self._step_fingers(cmd, dt, events)
        self._step_pads(events, dt)
        self._step_held(events)
        self._step_falling(dt, events)
        if events or self._table_dirty:
            self._table_dirty = True
            self._query_contacts()
            self._settle_contact()
        return events

    # --- internals -----------------------------------------------------------------------------
    def _update_kinematics(self, *, track: bool = True) -> None:
        # Arm and fingers at rest (waiting, pressing a bumper): the frames have not moved.
        key = (self.q.tobytes(), self.width_m)
        if key != self._kin_key:
            self._kin_key = key
            self._ref_tcp, self._jac, self._ref_grasp_pos = kinematics.tcp_pose_jacobian_grasps(
                self.q, self.width_m, self.config.pads
            )
        self._place_hand()
        if track:
            self._track_vertical_motion()

    def _place_hand(self) -> None:
        """The actual hand: the reference pose raised by the compliance's lift."""
        lift = self._lift_m
        placed_ref, placed_lift = self._placed_from
        if placed_ref is self._ref_tcp and lift == placed_lift:
            # The same reference (it is replaced when it moves, with its grasp frames, never
            # written into) and the same lift: the hand is where it was placed.
            return
        self._placed_from = (self._ref_tcp, lift)
        if lift == 0.0:
            self._tcp = self._ref_tcp
            self._grasp_pos = self._ref_grasp_pos
            return
        tcp = self._ref_tcp.copy()
        tcp[2, 3] += lift
        self._tcp = tcp
        grasp = self._ref_grasp_pos.copy()
        grasp[:, 2] += lift
        self._grasp_pos = grasp

    def _track_vertical_motion(self) -> None:
        dt = self.config.dt_s
        rows: list[list[float]] = self._grasp_pos.tolist()
        z = [row[2] for row in rows]
        prev_z, prev_vz = self._prev_grasp_z, self._vz_prev
        vz = [0.0] * len(z)
        accel = [0.0] * len(z)
        for k in range(len(z)):
            vz[k] = (z[k] - prev_z[k]) / dt
            accel[k] = (vz[k] - prev_vz[k]) / dt
        self._accel_z = accel
        self._vz_prev = vz
        self._prev_grasp_z = z

    def _held_weight_n(self) -> float:
        held = [o for o in self.objects if o.status == "held"]
        if not held:
            return 0.0
        return sum(
            (o.spec.item_mass_kg * o.held_items if o.spec.is_pile else o.spec.mass_kg)
            * physics.G_MPS2
            for o in held
        )

    def _finger_axis_angle(self) -> float:
        y = self._tcp[:3, 1]
        return math.atan2(y[1], y[0])

    def _finger_axis_xy(self) -> tuple[float, float]:
        """The fingers' closing axis (the TCP's y axis) in the table plane, unit length.

        In plain floats rather than np.linalg.norm and ``@``, which go through BLAS: its kernel
        depends on the CPU and rounds differently from one to the next.
        """
        axis: list[float] = self._tcp[:2, 1].tolist()
        yx, yy = axis
        norm = max(math.sqrt(yx * yx + yy * yy), 1e-9)
        return yx / norm, yy / norm

    def _between_fingers(self, o: _Obj, *, caught: bool = False) -> bool:
        """Is the object where closing fingers would take it: straddled and reached?

        Args:
            caught: the closing fingers already have it between them. A finger that touches it
                first slides it over the table toward the other finger, so only its fit, not
                its centring, still matters.
        """
        if o.status != "table":
            return False
        tcp_xyz: list[float] = self._tcp[:3, 3].tolist()
        tcp_x, tcp_y, tcp_z = tcp_xyz
        rx, ry = o.x - tcp_x, o.y - tcp_y
        yx, yy = self._finger_axis_xy()
        # The finger axis and its normal in the table plane, (yx, yy) and (−yy, yx).
        along = rx * yx + ry * yy
        across = -rx * yy + ry * yx
        extent = o.spec.extent_along_m(self._finger_axis_angle(), o.yaw)
        across_extent = o.spec.extent_along_m(self._finger_axis_angle() + math.pi / 2, o.yaw)
        hand = self.config.hand
        # A fingertip landing on a rounded shoulder slides off it and pushes the object toward
        # the other finger (self-centring); a box's square edge allows much less of that.
        centring = _edge_allowance_m(o.spec.shape)
        centred = caught or abs(along) <= 0.5 * (self.width_m - extent) + centring
        fits = extent <= self.width_m and centred
        overlap_across = abs(across) <= 0.5 * (across_extent + hand.finger_width_m) - 0.004
        # Fingertips must be below the top and above the table (a little height to squeeze).
        reached = o.z + 0.004 <= tcp_z <= o.top_z - 0.005
        return fits and overlap_across and reached

    def _step_fingers(self, cmd: RobotCommand, dt: float, events: list[WorldEvent]) -> None:
        hand = self.config.hand
        if cmd.finger in ("open", "close"):
            self._finger_mode = cmd.finger
        if self._finger_mode == "open":
            self._closing_on.clear()
            if self._rigid_obj >= 0:
                self._release(self._rigid_obj, events, "opened")
            self.width_m = min(hand.max_width_m, self.width_m + hand.speed_mps * dt)
            return
        if self._rigid_obj >= 0 or self.width_m <= 0.0:
            return
        # Closing: find what the fingers will meet.
        candidates = [
            i
            for i, o in enumerate(self.objects)
            if self._between_fingers(o, caught=i in self._closing_on)
        ]
        self._closing_on = set(candidates)
        new_width = max(0.0, self.width_m - hand.speed_mps * dt)
        for i in candidates:
            o = self.objects[i]
            extent = o.spec.extent_along_m(self._finger_axis_angle(), o.yaw)
            if new_width <= extent:
                new_width = extent
                self._push_between_fingers(o, new_width, extent)
                self._rigid_obj = i
                self._grasp_rigid(i)
                break
            self._push_between_fingers(o, new_width, extent)
        self.width_m = new_width

    def _push_between_fingers(self, o: _Obj, width_m: float, extent_m: float) -> None:
        """A closing finger that reaches the object's side slides it over the table toward the
        other finger: it stays within ``(width − extent) / 2`` of the centre line."""
        tcp_xyz: list[float] = self._tcp[:3, 3].tolist()
        tcp_x, tcp_y, _ = tcp_xyz
        yx, yy = self._finger_axis_xy()
        along = (o.x - tcp_x) * yx + (o.y - tcp_y) * yy
        room = max(0.0, 0.5 * (width_m - extent_m))
        if abs(along) <= room:
            return
        shift = along - math.copysign(room, along)
        o.x -= shift * yx
        o.y -= shift * yy
        self._table_dirty = True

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
        (object index, x, y, top z, footprint radius), plain floats, tallest first.

        The query stops at the first object whose top is below the hand. Among objects of equal
        height the stable sort keeps index order, so the query still picks, of several equally
        deep contacts, the object with the lowest index, as a scan in index order would.
        """
        self._table_list = sorted(
            (
                (i, o.x, o.y, o.top_z, o.spec.footprint_radius_m)
                for i, o in enumerate(self.objects)
                if o.status == "table" and not o.falling
            ),
            key=lambda entry: -entry[3],
        )
        tops = [entry[3] for entry in self._table_list]
        self._max_top_z = max(tops, default=self.config.scene.table_z_m)
        self._table_dirty = False

    def _query_contacts(self) -> None:
        """For each fingertip and pad: the object it presses on and how deep, at the reference.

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
        gp: list[list[float]] = self._ref_grasp_pos.tolist()
        cx, cy, cz = gp[0]
        y_axis: list[float] = self._ref_tcp[:3, 1].tolist()
        yx, yy, yz = y_axis
        half_finger = 0.5 * cfg.hand.finger_width_m
        half = 0.5 * self.width_m + half_finger
        tips = [
            [cx + half * yx, cy + half * yy, cz + half * yz],
            [cx - half * yx, cy - half * yy, cz - half * yz],
        ]
        self._tip_depth = [table_z - tips[0][2], table_z - tips[1][2]]
        self._pad_touch_cache = [_NO_PAD_TOUCH] * n_pads
        lowest = min(min([p[2] for p in gp]), tips[0][2], tips[1][2])
        if lowest > self._max_top_z:
            # The whole hand is above everything: nothing touches (most of the time).
            return
        reach = cfg.pad.active_radius_m
        tip_depth = list(self._tip_depth)
        best = [(-1, -1.0, 0.0, 0.0)] * n_pads
        # Every contact point lies within hand_r of the TCP, along the hand's unit axes: the
        # fingertips half a finger span out, the pads beside them and a little below. An object
        # farther (in xy) than that plus its footprint and the longest reach cannot be touched
        # by any of them (triangle inequality; the 1 mm margin dwarfs any rounding), so it is
        # skipped unexamined.
        pads_geo = cfg.pads
        hand_r = max(half, pads_geo.below_tips_m + 0.5 * self.width_m + pads_geo.lateral_m)
        hand_reach_m = hand_r + max(reach, half_finger) + 1e-3
        for i, ox, oy, top, r in self._table_list:
            if top < lowest:
                break  # tallest first: every object from here on is below the hand
            far_m = hand_reach_m + r
            if (ox - cx) * (ox - cx) + (oy - cy) * (oy - cy) > far_m * far_m:
                continue
            for t, tip in enumerate(tips):
                dx, dy = tip[0] - ox, tip[1] - oy
                # Reach of the fingertip's pad beyond its centre, along the finger axis.
                r_tip = r + half_finger
                if dx * dx + dy * dy <= r_tip * r_tip and top - tip[2] > tip_depth[t]:
                    sign = 1.0 if t == 0 else -1.0
                    if self._finger_over(i, tip, sign, y_axis):
                        tip_depth[t] = top - tip[2]
            for k in range(n_pads):
                pad = gp[1 + k]
                depth = top - pad[2]
                if depth < 0.0 or depth <= best[k][1]:
                    continue
                dx, dy = pad[0] - ox, pad[1] - oy
                if dx * dx + dy * dy <= (r + reach) ** 2:
                    best[k] = (i, depth, dx, dy)
        self._tip_depth = tip_depth
        for k, (i, depth, dx, dy) in enumerate(best):
            if i >= 0:
                self._pad_touch_cache[k] = (i, depth, np.array([dx, dy]))

    def _finger_over(self, i: int, tip: list[float], sign: float, y_axis: list[float]) -> bool:
        """Does the fingertip (centre ``tip``, opening outward along ``sign``·y) stand on the
        object's top? Three points across the fingertip's pad: its inner face (1 mm in), its
        centre and its outer face (1 mm in). A finger beside an object, as closing fingers are,
        is not on it; nor is one that lands within the edge allowance ``_between_fingers``
        grants on an object that fits between the fingers (it slides off the rounded shoulder,
        or the box's edge, pushing the object toward the other finger)."""
        o = self.objects[i]
        c, s_ = math.cos(o.yaw), math.sin(o.yaw)
        half_w = 0.5 * self.config.hand.finger_width_m - 0.001
        spec = o.spec
        # Sliding off the edge needs room between the fingers for the object to move into.
        fits = spec.extent_along_m(self._finger_axis_angle(), o.yaw) <= self.width_m
        edge = _edge_allowance_m(spec.shape) if fits else 0.0
        for shift in (-half_w, 0.0, half_w):
            px = tip[0] + sign * shift * y_axis[0] - o.x
            py = tip[1] + sign * shift * y_axis[1] - o.y
            if spec.shape == "box":
                lx, ly = c * px + s_ * py, -s_ * px + c * py
                if abs(lx) <= 0.5 * spec.size_x_m - edge and abs(ly) <= 0.5 * spec.size_y_m - edge:
                    return True
                continue
            r2 = px * px + py * py
            outer = (o.pile_radius_m if spec.is_pile else 0.5 * spec.diameter_m) - edge
            inner = 0.5 * spec.inner_diameter_m if spec.shape == "ring" else 0.0
            if inner * inner <= r2 <= outer * outer:
                return True
        return False

    def _pad_touch(self, k: int) -> tuple[int, float, FloatArray]:
        """The object pad k presses on: (index, depth of its frame below the object's top [m]
        at the actual pose, xy offset) or (-1, 0, ...)."""
        i, depth, offset = self._pad_touch_cache[k]
        if i < 0:
            return self._pad_touch_cache[k]
        depth -= self._lift_m
        if depth < 0.0:
            return (-1, 0.0, offset)
        return (i, depth, offset)

    # --- the compliant, force-limited contact ------------------------------------------------
    def _contact_points(self) -> list[tuple[float, float, float]]:
        """Every point pressing on something at the reference pose.

        Returns:
            (depth [m], stiffness of its first ``travel`` metres [N/m], travel [m]) per point;
            beyond its travel a point meets the rigid stiffness (a pad's foam bottoms out).
        """
        cfg = self.config
        stiff = cfg.rigid_contact_npm
        points = [(d, stiff, math.inf) for d in self._tip_depth if d > 0.0]
        table_z = cfg.scene.table_z_m
        retract = physics.membrane_retraction_m(self.pressure_psi, cfg.pad)
        foam = cfg.pad.thickness_m
        pad_z: list[float] = self._ref_grasp_pos[1:, 2].tolist()
        for k, z in enumerate(pad_z):
            depth = table_z - z
            i, compression, _ = self._pad_touch_cache[k]
            if i >= 0 and compression > depth:
                depth = compression
            # The membrane's face has drawn back toward the foam: it is compressed less.
            depth -= retract
            if depth > 0.0:
                points.append((depth, cfg.pad.stiffness_npm, foam))
        return points

    def _force_at(
        self, points: list[tuple[float, float, float]], lift_m: float
    ) -> tuple[float, float]:
        """Contact force [N] with the hand ``lift_m`` above its reference, and how fast [N/m] it
        falls as the hand rises. Convex and decreasing in the lift."""
        rigid = self.config.rigid_contact_npm
        force = 0.0
        slope = 0.0
        for depth, k_soft, travel in points:
            d = depth - lift_m
            if d <= 0.0:
                continue
            if d <= travel:
                force += k_soft * d
                slope += k_soft
            else:
                force += k_soft * travel + rigid * (d - travel)
                slope += rigid
        return force, slope

    def _equilibrium_lift(
        self, points: list[tuple[float, float, float]], force_n: float | None
    ) -> float:
        """The lift at which the contact force equals the arm's spring (``force_n`` None) or a
        given force. Newton's method from below: exact on each linear piece, and monotone
        because both residuals are convex and decreasing."""
        k_arm = self.config.arm_stiffness_npm
        lift = 0.0
        for _ in range(16):
            force, slope = self._force_at(points, lift)
            if force_n is None:
                residual, rate = force - k_arm * lift, slope + k_arm
            else:
                residual, rate = force - force_n, slope
            if residual <= 1e-9 or rate <= 0.0:
                break
            lift += residual / rate
        return lift

    def _settle_contact(self) -> None:
        """Put the hand where the arm's stiffness balances the contact, within the force limit."""
        cfg = self.config
        points = self._contact_points()
        lift = self._equilibrium_lift(points, None) if points else 0.0
        force = cfg.arm_stiffness_npm * lift
        if force > cfg.arm_force_limit_n:
            # Saturated: the arm pushes no harder. Its reference is held back where the force
            # limit leaves it (the real arm would stop with a reflex here).
            at_limit = self._equilibrium_lift(points, cfg.arm_force_limit_n)
            windup = cfg.arm_force_limit_n / cfg.arm_stiffness_npm
            self._raise_reference(at_limit - windup)
            points = self._contact_points()
            lift = self._equilibrium_lift(points, None) if points else 0.0
            # The linearised correction can leave micrometres of excess: the limit holds.
            lift = min(lift, cfg.arm_force_limit_n / cfg.arm_stiffness_npm)
            force = cfg.arm_stiffness_npm * lift
        self._lift_m = lift
        self._contact_force_n = force
        self._place_hand()

    def _raise_reference(self, dz_m: float) -> None:
        """Move the arm's reference up by ``dz_m`` (damped least squares on the TCP Jacobian)."""
        if dz_m <= 0.0:
            return
        jac = self._jacobian()
        task = np.array([0.0, 0.0, dz_m, 0.0, 0.0, 0.0])
        dq = kinematics.damped_pseudoinverse_step(jac, task, 1e-8)
        self.q = np.minimum(np.maximum(self.q + dq, kinematics.Q_MIN_RAD), kinematics.Q_MAX_RAD)
        self._update_kinematics(track=False)
        self._query_contacts()

    def _step_pads(self, events: list[WorldEvent], dt_s: float) -> None:
        pad = self.config.pad
        held_by = {o.held_by for o in self.objects if o.status == "held"}
        retract = physics.membrane_retraction_m(self.pressure_psi, pad)
        for k, contact in enumerate(self._pads):
            if 1 + k in held_by:
                continue
            i, depth, offset = self._pad_touch(k)
            if i >= 0:
                o = self.objects[i]
                if contact.obj != i:
                    self._pads[k] = contact = _PadContact(obj=i)
                    contact.touched_under_vacuum = self.pressure_psi < pad.grip_threshold_psi
                compression = min(max(depth - retract, 0.0), pad.thickness_m)
                preload = pad.stiffness_npm * compression
                ox, oy = float(offset[0]), float(offset[1])
                gx, gy = contact.geometry_at
                if math.hypot(ox - gx, oy - gy) > 2e-4:
                    pile_r = o.pile_radius_m if o.spec.is_pile else None
                    contact.overlap_m2, contact.overlap_centroid_m = physics.pad_contact_geometry(
                        o.spec, offset, o.yaw, pad, pile_radius_m=pile_r
                    )
                    contact.geometry_at = (ox, oy)
                target = physics.engagement_target(preload, pad)
                if contact.touched_under_vacuum:
                    # A stiffened membrane conforms no further than this share; what it already
                    # holds it keeps while the preload supports it.
                    cap = target * self.config.pre_vacuum_seal_factor
                    target = min(target, contact.engagement) if contact.engagement > cap else cap
                engagement = physics.engagement_step(
                    contact.engagement, target, self.pressure_psi, dt_s, pad
                )
                engagement = self._slide_seal(contact, engagement, ox, oy)
                contact.engagement = engagement
                contact.sealed_m2 = contact.overlap_m2 * o.spec.top_flat_fraction * engagement
                # Distance from the object's centre of mass to the centre of the seal.
                contact.centroid_offset_m = contact.overlap_centroid_m
                continue
            if contact.obj >= 0:
                # The pad has left the object's top face: does it take the object along?
                self._pad_lift(k, contact, events)
                self._pads[k] = _PadContact()

    def _slide_seal(self, contact: _PadContact, engagement: float, ox: float, oy: float) -> float:
        """Peel what a locked seal loses as the pad slides over the object (xy offsets [m]).

        The foam takes ``seal_slip_tolerance_m`` of slide in elastic shear; beyond it the seal's
        edge peels and its anchor follows the pad. An unlocked membrane just re-conforms.
        """
        pad = self.config.pad
        ax, ay = contact.anchor_xy
        if math.isnan(ax) or physics.lock_share(self.pressure_psi, pad) <= 0.0:
            contact.anchor_xy = (ox, oy)
            return engagement
        slide = math.hypot(ox - ax, oy - ay)
        excess = slide - pad.seal_slip_tolerance_m
        if excess <= 0.0:
            return engagement
        follow = excess / slide
        contact.anchor_xy = (ax + (ox - ax) * follow, ay + (oy - ay) * follow)
        # What peeled can only come back as a stiffened membrane conforms: no better than a
        # pad that touched under vacuum.
        contact.touched_under_vacuum = True
        return physics.slip_peel(engagement, excess, self.pressure_psi, pad)

    def _pad_lift(self, k: int, contact: _PadContact, events: list[WorldEvent]) -> None:
        o = self.objects[contact.obj]
        pad = self.config.pad
        if self.pressure_psi >= pad.grip_threshold_psi or contact.sealed_m2 <= 0.0:
            return
        accel = self._accel_z[1 + k]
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
        # Each pass changes only its own object's status: the list can be taken up front (a
        # comprehension is cheaper than testing 15 objects in the loop).
        for i, o in [(i, o) for i, o in enumerate(self.objects) if o.status == "held"]:
            pos = self._grasp_pos[o.held_by] + o.offset
            o.x, o.y, o.z = float(pos[0]), float(pos[1]), float(pos[2])
            accel = self._accel_z[o.held_by]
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
        for o in [o for o in self.objects if o.falling]:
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


# Compiled (riso_control/_native.py), these need their own pickling.
_native.pickle_by_fields(SimConfig)
