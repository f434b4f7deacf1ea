"""``rig.toml``: everything site-specific about the lab's rig, loaded into typed dataclasses.

A section that is absent means that device is not part of the rig (``riso hw check`` skips it);
a section that is present must be complete and valid, and any wrong or missing value raises
``RigError`` naming the field as ``[section] key``. See ``rig.example.toml`` for every field.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from riso_control.drivers.base import FloatArray
from riso_control.drivers.detection import CameraIntrinsics
from riso_control.drivers.pressure_serial import CalibrationError, PressureCalibration
from riso_control.kinematics import Q_MAX_RAD, Q_MIN_RAD


class RigError(ValueError):
    """A rig file is missing a field or has a wrong value; the message names the field."""


@dataclass(frozen=True)
class RobotConfig:
    host: str
    kind: Literal["fr3", "panda"]
    relative_dynamics_factor: float
    realtime: bool
    home_q_rad: tuple[float, ...]
    max_speed_mps: float
    max_rotation_radps: float


@dataclass(frozen=True)
class HandConfig:
    grasp_force_n: float
    speed_mps: float


@dataclass(frozen=True)
class PressureConfig:
    port: str
    baud: int
    calibration: PressureCalibration
    max_rate_hz: float
    keepalive_s: float


@dataclass(frozen=True)
class CameraConfig:
    serial: str | None
    width: int
    height: int
    fps: int
    mount: Literal["fixed", "hand"]
    #: ``T_base_cam`` for a fixed camera, ``T_flange_cam`` for one on the hand, shape (4, 4).
    extrinsic: FloatArray
    intrinsics_override: CameraIntrinsics | None
    table_z_m: float
    fit_plane: bool


@dataclass(frozen=True)
class GamepadConfig:
    index: int


@dataclass(frozen=True)
class RigConfig:
    """The whole rig; ``None`` for a device the rig does not have."""

    path: Path
    robot: RobotConfig | None
    hand: HandConfig | None
    pressure: PressureConfig | None
    camera: CameraConfig | None
    gamepad: GamepadConfig | None


class _Section:
    """Typed access to one table of the file, with errors that name ``[section] key``."""

    def __init__(self, name: str, data: Any) -> None:
        if not isinstance(data, Mapping):
            raise RigError(f"[{name}] must be a table")
        self.name = name
        self.data = data

    def _where(self, key: str) -> str:
        return f"[{self.name}] {key}"

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        if key not in self.data:
            if default is ...:
                raise RigError(f"{self._where(key)}: missing")
            return default
        return self.data[key]

    def str_(self, key: str, default: Any = ...) -> str:
        v = self.raw(key, default)
        if not isinstance(v, str) or not v:
            raise RigError(f"{self._where(key)}: must be a non-empty string, got {v!r}")
        return v

    def float_(
        self, key: str, default: Any = ..., *, lo: float = -math.inf, hi: float = math.inf
    ) -> float:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise RigError(f"{self._where(key)}: must be a number, got {v!r}")
        if not lo <= v <= hi:
            raise RigError(f"{self._where(key)}: must be within {lo}…{hi}, got {v}")
        return float(v)

    def int_(self, key: str, default: Any = ..., *, lo: int = 0, hi: int = 2**31) -> int:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise RigError(f"{self._where(key)}: must be an integer within {lo}…{hi}, got {v!r}")
        return v

    def bool_(self, key: str, default: Any = ...) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise RigError(f"{self._where(key)}: must be true or false, got {v!r}")
        return v

    def floats(self, key: str, n: int | None = None, default: Any = ...) -> tuple[float, ...]:
        v = self.raw(key, default)
        if not isinstance(v, list) or any(
            isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) for x in v
        ):
            raise RigError(f"{self._where(key)}: must be a list of numbers")
        if n is not None and len(v) != n:
            raise RigError(f"{self._where(key)}: needs {n} numbers, got {len(v)}")
        return tuple(float(x) for x in v)

    def choice(self, key: str, options: tuple[str, ...], default: Any = ...) -> str:
        v = self.str_(key, default)
        if v not in options:
            raise RigError(f"{self._where(key)}: must be one of {', '.join(options)}, got {v!r}")
        return v


def _robot(s: _Section) -> RobotConfig:
    home = s.floats("home_q_rad", 7)
    if any(not lo <= q <= hi for q, lo, hi in zip(home, Q_MIN_RAD, Q_MAX_RAD, strict=True)):
        raise RigError("[robot] home_q_rad: outside the joint limits")
    kind = s.choice("kind", ("fr3", "panda"), "fr3")
    return RobotConfig(
        host=s.str_("host"),
        kind="fr3" if kind == "fr3" else "panda",
        relative_dynamics_factor=s.float_("relative_dynamics_factor", 0.1, lo=0.01, hi=1.0),
        realtime=s.bool_("realtime", True),
        home_q_rad=home,
        max_speed_mps=s.float_("max_speed_mps", 0.15, lo=0.0, hi=0.5),
        max_rotation_radps=s.float_("max_rotation_radps", 0.5, lo=0.0, hi=2.0),
    )


def _pressure(s: _Section) -> PressureConfig:
    psi = s.floats("calibration_psi")
    volts = s.floats("calibration_volts")
    try:
        cal = PressureCalibration(
            psi=psi,
            volts=volts,
            safe_min_psi=s.float_("safe_min_psi", lo=-14.7, hi=10.0),
            safe_max_psi=s.float_("safe_max_psi", lo=-14.7, hi=10.0),
        )
    except CalibrationError as exc:
        raise RigError(f"[pressure] calibration_psi/calibration_volts: {exc}") from exc
    return PressureConfig(
        port=s.str_("port"),
        baud=s.int_("baud", 115200, lo=1200, hi=4_000_000),
        calibration=cal,
        max_rate_hz=s.float_("max_rate_hz", 50.0, lo=1.0, hi=200.0),
        keepalive_s=s.float_("keepalive_s", 0.5, lo=0.05, hi=10.0),
    )


def _extrinsic(s: _Section) -> FloatArray:
    rows = s.raw("extrinsic")
    if not isinstance(rows, list) or len(rows) != 4:
        raise RigError("[camera] extrinsic: must be a 4×4 matrix (four rows of four numbers)")
    m = np.array([_Section("camera", {"row": r}).floats("row", 4) for r in rows])
    r = m[:3, :3]
    if not np.allclose(m[3], [0, 0, 0, 1]) or not np.allclose(r @ r.T, np.eye(3), atol=1e-3):
        raise RigError("[camera] extrinsic: not a rigid transform (rotation not orthonormal)")
    if np.linalg.det(r) < 0:
        raise RigError("[camera] extrinsic: rotation is a reflection (det < 0)")
    return m


def _camera(s: _Section) -> CameraConfig:
    width = s.int_("width", 640, lo=1, hi=4096)
    height = s.int_("height", 480, lo=1, hi=4096)
    intr = None
    if s.has("intrinsics"):
        i = _Section("camera.intrinsics", s.raw("intrinsics"))
        intr = CameraIntrinsics(
            width=width,
            height=height,
            fx=i.float_("fx", lo=1.0),
            fy=i.float_("fy", lo=1.0),
            cx=i.float_("cx", lo=0.0, hi=float(width)),
            cy=i.float_("cy", lo=0.0, hi=float(height)),
        )
    serial = s.raw("serial", None)
    if serial is not None and (not isinstance(serial, str) or not serial):
        raise RigError("[camera] serial: must be the camera's serial number as a string")
    mount = s.choice("mount", ("fixed", "hand"), "fixed")
    return CameraConfig(
        serial=serial,
        width=width,
        height=height,
        fps=s.int_("fps", 30, lo=1, hi=90),
        mount="fixed" if mount == "fixed" else "hand",
        extrinsic=_extrinsic(s),
        intrinsics_override=intr,
        table_z_m=s.float_("table_z_m", 0.0, lo=-1.0, hi=1.0),
        fit_plane=s.bool_("fit_plane", False),
    )


def parse_rig(data: Mapping[str, Any], path: Path = Path("rig.toml")) -> RigConfig:
    """Validate a parsed rig file. Raises ``RigError`` naming the first bad field."""
    known = {"robot", "hand", "pressure", "camera", "gamepad"}
    unknown = set(data) - known
    if unknown:
        raise RigError(f"unknown section(s) {sorted(unknown)}; expected some of {sorted(known)}")

    def sec(name: str) -> _Section | None:
        return _Section(name, data[name]) if name in data else None

    robot = sec("robot")
    hand = sec("hand")
    pressure = sec("pressure")
    camera = sec("camera")
    gamepad = sec("gamepad")
    if hand is not None and robot is None:
        raise RigError("[hand] needs a [robot] section: the hand is served by the arm's controller")
    return RigConfig(
        path=path,
        robot=_robot(robot) if robot else None,
        hand=HandConfig(
            grasp_force_n=hand.float_("grasp_force_n", 20.0, lo=0.0, hi=140.0),
            speed_mps=hand.float_("speed_mps", 0.05, lo=0.001, hi=0.2),
        )
        if hand
        else None,
        pressure=_pressure(pressure) if pressure else None,
        camera=_camera(camera) if camera else None,
        gamepad=GamepadConfig(index=gamepad.int_("index", 0, lo=0, hi=15)) if gamepad else None,
    )


def load_rig(path: Path | str) -> RigConfig:
    """Read and validate a rig file.

    Raises:
        RigError: the file is missing, not TOML, or has a wrong or missing value (named).
    """
    p = Path(path)
    try:
        text = p.read_text("utf-8")
    except OSError as exc:
        raise RigError(f"cannot read rig file {p}: {exc.strerror}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"{p} is not valid TOML: {exc}") from exc
    try:
        return parse_rig(data, p)
    except RigError as exc:
        raise RigError(f"{p}: {exc}") from exc
