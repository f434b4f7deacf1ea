"""The rig as a station backend: arm, hand, pad regulator and camera behind ``Backend``.

The controller, the server and the pages are the same for the simulator and the rig; this module
is the only difference. It turns the controller's ``RobotCommand`` into device calls (a short-lived
joint-velocity motion re-issued every tick, so a silent loop stops the arm by itself) and reads
the devices back into one ``RobotState``.

A real rig has no ground truth of what a grasp did, so the world events the trial segmentation
needs are inferred from the gripper: a grasp (fingers closed on something, or pads switched to
grip) followed by 3 cm of lift is "lifted"; a release is "landed", in the bin when the TCP is over
the bin. The object is the detected (or laid-out) object nearest to the grasping frame. The
experimenter confirms or overrides every outcome on the dashboard.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from riso_control import kinematics
from riso_control.catalog import ObjectSpec
from riso_control.drivers.base import (
    Arm,
    Device,
    FloatArray,
    Gripper,
    ObjectDetector,
    PressureRegulator,
)
from riso_control.physics import PadParams
from riso_control.records import ObjectStatus, ObjectView, RobotCommand, RobotState, WorldEvent
from riso_control.scene import Placement, SceneGeometry

log = logging.getLogger(__name__)

#: How long each velocity motion lasts [s]: a few periods, so a late tick does not stop the arm,
#: and a dead loop stops it within this time.
MOTION_HOLD_S = 0.05
LIFT_M = 0.03


@dataclass
class _Grasp:
    frame: int
    object: str
    start_z_m: float
    lifted: bool = False


@dataclass
class RigBackend:
    """Devices composed into a backend. Every device is already connected.

    The loop thread ticks it while a request thread may prepare the next run on it (a rig has one
    arm, so a server keeps one backend for its whole life): a lock makes each call atomic.
    """

    arm: Arm
    gripper: Gripper
    pressure: PressureRegulator
    specs: tuple[ObjectSpec, ...]
    detector: ObjectDetector | None = None
    dt_s: float = 0.01
    scene: SceneGeometry = field(default_factory=SceneGeometry)
    grip_threshold_psi: float = PadParams().grip_threshold_psi
    _objects: list[ObjectView] = field(default_factory=list)
    _grasp: _Grasp | None = None
    _last_finger: str = "open"
    _events: list[WorldEvent] = field(default_factory=list)
    _state: RobotState | None = None
    _force_n: float = 0.0
    #: A velocity motion was sent since the last stop (so a zero command must stop the arm).
    _moving: bool = False
    _lock: threading.RLock = field(default_factory=threading.RLock)

    def __post_init__(self) -> None:
        self.refresh_objects()

    # --- Backend -------------------------------------------------------------------------------
    def read_state(self) -> RobotState:
        with self._lock:
            return self._read_state()

    def _read_state(self) -> RobotState:
        arm = self.arm.read_state()
        hand = self.gripper.read_state()
        pressure = self.pressure.commanded_psi
        state = RobotState(
            t_s=arm.t_s,
            q_rad=arm.q_rad,
            dq_radps=arm.dq_radps,
            gripper_width_m=hand.width_m,
            grip_force_n=self._force_n if hand.grasped else 0.0,
            pressure_psi=pressure,
            wrench_ext=arm.wrench_ext,
            grasped=hand.grasped,
        )
        self._state = state
        self._infer_events(state, arm.ee_pose)
        return state

    def send(self, command: RobotCommand) -> None:
        with self._lock:
            self._send(command)

    def _send(self, command: RobotCommand) -> None:
        dq = np.asarray(command.dq_radps, dtype=np.float64)
        if not np.all(np.isfinite(dq)):
            self._moving = False
            self.arm.stop()
            return
        if np.any(dq):
            self._moving = True
            self.arm.send_joint_velocity(dq, MOTION_HOLD_S)
        elif self._moving:
            # Stop once, on the first zero command: stopping an arm at rest every idle tick
            # costs a round trip to the robot (about 1 ms) that the 10 ms period cannot spare.
            self._moving = False
            self.arm.stop()
        self.pressure.set_pressure_psi(command.pressure_setpoint_psi)
        self._force_n = command.grip_force_n
        if command.finger == "close" and self._last_finger != "close":
            self.gripper.grasp(0.0, command.grip_force_n)
            self._last_finger = "close"
        elif command.finger == "open" and self._last_finger != "open":
            self.gripper.open()
            self._last_finger = "open"

    def advance(self) -> list[WorldEvent]:
        # Time passes by itself on a rig; the loop's clock paces the ticks.
        with self._lock:
            events, self._events = self._events, []
        return events

    def objects(self) -> list[ObjectView]:
        with self._lock:
            return list(self._objects)

    def clear_object(self, name: str) -> None:
        with self._lock:
            self._set_status(name, "cleared")

    # --- world model ---------------------------------------------------------------------------
    def refresh_objects(self) -> None:
        """Ask the camera what is on the table (names matched to the catalog by size)."""
        if self.detector is None:
            return
        by_name = {s.name: s for s in self.specs}
        views = []
        for det in self.detector.detect():
            if det.name is None or det.name not in by_name:
                continue
            views.append(
                ObjectView(
                    name=det.name,
                    grasp=by_name[det.name].grasp,
                    centre_m=det.centre_m,
                    height_m=det.height_m,
                    yaw_rad=det.yaw_rad,
                    status="table",
                )
            )
        with self._lock:
            self._objects = views

    def set_layout(self, views: list[ObjectView]) -> None:
        """Use the run's planned layout when there is no camera (the experimenter placed them)."""
        with self._lock:
            self._objects = list(views)

    def reset_for_run(self, planned: list[ObjectView]) -> None:
        """A new run's table: what the camera sees, or else the planned layout (the experimenter
        placed the objects per the setup sheet). Nothing inferred from the last run carries over.
        """
        with self._lock:
            self._grasp = None
            self._events = []
            if self.detector is not None:
                self.refresh_objects()
            else:
                self.set_layout(planned)

    def _nearest(self, point: FloatArray) -> str | None:
        live = [o for o in self._objects if o.status == "table"]
        if not live:
            return None
        return min(live, key=lambda o: float(np.hypot(*(o.centre_m[:2] - point[:2])))).name

    def _infer_events(self, state: RobotState, ee_pose: FloatArray) -> None:
        frames = kinematics.grasp_frame_positions(ee_pose, state.gripper_width_m)
        t = state.t_s
        gripping_pad = state.pressure_psi < self.grip_threshold_psi
        holding = state.grasped or gripping_pad
        if self._grasp is None and holding:
            frame = 0 if state.grasped else 1
            name = self._nearest(frames[frame])
            if name is not None:
                self._grasp = _Grasp(frame, name, float(frames[frame][2]))
        elif self._grasp is not None and not holding:
            g = self._grasp
            self._grasp = None
            if g.lifted:
                tcp = ee_pose[:3, 3]
                in_bin = self.scene.bin.contains(float(tcp[0]), float(tcp[1]))
                self._events.append(
                    WorldEvent(t, "landed", g.object, "", 1, "bin" if in_bin else "table")
                )
                self._set_status(g.object, "in_bin" if in_bin else "dropped")
        if self._grasp is not None and not self._grasp.lifted:
            g = self._grasp
            if float(frames[g.frame][2]) - g.start_z_m > LIFT_M:
                g.lifted = True
                grasp = "rigid" if g.frame == 0 else "soft_1"
                self._events.append(WorldEvent(t, "lifted", g.object, grasp))
                self._set_status(g.object, "held")

    def _set_status(self, name: str, status: ObjectStatus) -> None:
        self._objects = [o if o.name != name else _with_status(o, status) for o in self._objects]

    def close(self) -> None:
        for device in (self.arm, self.gripper, self.pressure, self.detector):
            if device is None:
                continue
            try:
                device.close()
            except Exception:
                log.exception("closing %s failed", getattr(device, "name", device))


def _with_status(o: ObjectView, status: ObjectStatus) -> ObjectView:
    return ObjectView(o.name, o.grasp, o.centre_m, o.height_m, o.yaw_rad, status, o.remaining)


def planned_views(
    specs: Sequence[ObjectSpec], layout: Sequence[Placement], table_z_m: float = 0.0
) -> list[ObjectView]:
    """The objects of a run's planned layout as the controller sees them, all on the table.

    Args:
        specs: the protocol's catalog; placements of names not in it are skipped.
        layout: where the setup sheet puts each object (base frame).
        table_z_m: the table top's height in the base frame [m].

    Returns:
        One view per placement, centred half its height above the table, as the simulator's are.
    """
    by_name = {s.name: s for s in specs}
    return [
        ObjectView(
            name=p.name,
            grasp=by_name[p.name].grasp,
            centre_m=np.array([p.x_m, p.y_m, table_z_m + 0.5 * by_name[p.name].height_m]),
            height_m=by_name[p.name].height_m,
            yaw_rad=p.yaw_rad,
            status="table",
        )
        for p in layout
        if p.name in by_name
    ]


def hardware_backend(rig_path: Path | None, specs: tuple[ObjectSpec, ...]) -> RigBackend:
    """Connect every device ``rig.toml`` names and compose them into a backend.

    The devices come from ``drivers/factory.py``, as ``riso hw check``'s do.

    Raises:
        ValueError: no rig file, or the rig lacks the arm, the hand or the pad regulator.
        DeviceError: a device does not answer, or has no driver (a Panda's hand); the message
            names it.
    """
    from riso_control.drivers.factory import make_arm, make_detector, make_gripper, make_regulator
    from riso_control.drivers.rig import load_rig

    if rig_path is None:
        raise ValueError("the hardware backend needs --rig rig.toml")
    rig = load_rig(rig_path)
    if rig.robot is None or rig.pressure is None:
        raise ValueError(f"{rig_path}: the hardware backend needs [robot] and [pressure] sections")
    arm = make_arm(rig.robot)
    hand = make_gripper(rig.robot)
    pressure = make_regulator(rig.pressure)
    detector: ObjectDetector | None = None
    if rig.camera is not None:
        detector = make_detector(rig.camera, specs, arm)
    connected: list[Device] = []
    try:
        for device in (arm, hand, pressure, detector):
            if device is not None:
                device.connect()
                connected.append(device)
        backend = RigBackend(arm, hand, pressure, specs, detector)
        if not math.isfinite(backend.pressure.commanded_psi):
            raise ValueError("pad regulator reports a non-finite pressure")
    except BaseException:
        # The arm's controller takes one client at a time: a connection left open by a failed
        # start-up would make every later attempt hang.
        for opened in reversed(connected):
            try:
                opened.close()
            except Exception:
                log.exception("closing %s failed", getattr(opened, "name", opened))
        raise
    return backend
