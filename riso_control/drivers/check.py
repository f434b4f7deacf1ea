"""``riso hw check``: connect to every device the rig file configures and report each one.

Each device is tried on its own, so one failure never hides another; the CLI exits 0 only when
every report is ``ok``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from riso_control.drivers.base import DeviceError
from riso_control.drivers.factory import (
    make_arm,
    make_camera,
    make_gripper,
    make_input,
    make_regulator,
)
from riso_control.drivers.rig import RigConfig, RigError, load_rig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DeviceReport:
    """One device's answer: what it is, whether it answered, and its state or the reason."""

    device: str
    ok: bool
    detail: str

    def __str__(self) -> str:
        return f"{'ok  ' if self.ok else 'FAIL'} {self.device}: {self.detail}"


def _check_robot(rig: RigConfig) -> list[DeviceReport]:
    assert rig.robot is not None
    reports: list[DeviceReport] = []
    arm = make_arm(rig.robot)
    try:
        with arm:
            s = arm.read_state()
            detail = _arm_detail(s.q_rad, s.ee_position_m, s.t_s)
            if s.has_errors:
                detail += "; reports errors (run error recovery from Desk or the console)"
            reports.append(DeviceReport(arm.name, not s.has_errors, detail))
    except DeviceError as exc:
        reports.append(DeviceReport(arm.name, False, str(exc)))
    if rig.hand is not None:
        try:
            hand = make_gripper(rig.robot)
        except DeviceError as exc:
            return [*reports, DeviceReport("Franka Hand", False, str(exc))]
        try:
            with hand:
                g = hand.read_state()
            reports.append(
                DeviceReport(
                    hand.name,
                    True,
                    f"width {g.width_m * 1000:.1f} mm of {g.max_width_m * 1000:.1f} mm, "
                    f"{'holding' if g.grasped else 'empty'}",
                )
            )
        except DeviceError as exc:
            reports.append(DeviceReport(hand.name, False, str(exc)))
    return reports


def _arm_detail(q: np.ndarray, ee: np.ndarray, t_s: float) -> str:
    qs = ", ".join(f"{x:+.3f}" for x in q)
    return f"q [{qs}] rad, TCP ({ee[0]:.3f}, {ee[1]:.3f}, {ee[2]:.3f}) m, robot time {t_s:.3f} s"


def _check_pressure(rig: RigConfig) -> DeviceReport:
    assert rig.pressure is not None
    cfg = rig.pressure
    reg = make_regulator(cfg)
    with reg:
        volts = cfg.calibration.volts_for(reg.commanded_psi)
        # The firmware never answers: "answered" means the port opened and took a frame.
        ok = reg.frames_sent > 0 and reg.connected
    return DeviceReport(
        reg.name,
        ok,
        f"port open, commanded {reg.commanded_psi:+.2f} psi ({volts:.2f} V); open loop, "
        "the firmware sends no reply",
    )


def _check_camera(rig: RigConfig) -> DeviceReport:
    assert rig.camera is not None
    cam = make_camera(rig.camera)
    with cam:
        depth = cam.read_depth_m()
    valid = depth[depth > 0]
    intr = cam.intrinsics
    assert intr is not None
    median = float(np.median(valid)) if valid.size else float("nan")
    return DeviceReport(
        cam.name,
        valid.size > 0,
        f"{intr.width}×{intr.height}, fx {intr.fx:.1f} fy {intr.fy:.1f}, "
        f"{100.0 * valid.size / depth.size:.0f} % valid depth, median {median:.3f} m",
    )


def _check_gamepad(rig: RigConfig) -> DeviceReport:
    assert rig.gamepad is not None
    pad = make_input(rig.gamepad)
    with pad:
        snap = pad.read()
    if snap is None:
        return DeviceReport(pad.name, False, "opened but gave no reading")
    return DeviceReport(pad.name, True, f"axes {[round(a, 2) for a in snap.axes]}")


def check_rig(path: Path | str) -> list[DeviceReport]:
    """Connect to each configured device and report its state or why it failed.

    A rig file that cannot be loaded gives a single failed report naming the bad field.
    """
    try:
        rig = load_rig(path)
    except RigError as exc:
        return [DeviceReport("rig file", False, str(exc))]
    reports: list[DeviceReport] = []
    checks: list[tuple[str, bool, object]] = [
        ("robot", rig.robot is not None, _check_robot),
        ("pad pressure regulator", rig.pressure is not None, _check_pressure),
        ("camera", rig.camera is not None, _check_camera),
        ("gamepad", rig.gamepad is not None, _check_gamepad),
    ]
    for label, configured, check in checks:
        if not configured:
            continue
        try:
            result = check(rig)  # type: ignore[operator]
        except DeviceError as exc:
            result = DeviceReport(label, False, str(exc))
        except Exception as exc:
            log.exception("%s check crashed", label)
            result = DeviceReport(label, False, f"unexpected {type(exc).__name__}: {exc}")
        reports.extend(result if isinstance(result, list) else [result])
    if not reports:
        reports.append(DeviceReport("rig file", False, "configures no devices"))
    return reports
