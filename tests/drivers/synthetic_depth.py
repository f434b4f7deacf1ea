"""A pinhole ray caster for depth images of boxes and cylinders standing on a table.

Used to test the detector with known ground truth; lengths in metres, base frame (z up, table
at z = 0), camera frame x right, y down, z along the optical axis (RealSense convention).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from riso_control.drivers.detection import CameraIntrinsics

FloatArray = npt.NDArray[np.float64]

INTRINSICS = CameraIntrinsics(width=640, height=480, fx=605.0, fy=604.0, cx=321.5, cy=242.0)


@dataclass(frozen=True)
class Box:
    x_m: float
    y_m: float
    size_x_m: float
    size_y_m: float
    height_m: float
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class Cylinder:
    x_m: float
    y_m: float
    diameter_m: float
    height_m: float


def look_down_pose(
    eye_m: tuple[float, float, float], tilt_rad: float = 0.0, yaw_rad: float = 0.0
) -> FloatArray:
    """T_base_cam of a camera at ``eye_m`` looking straight down, tilted about its x axis."""
    # Looking down: camera z = base −z; camera x = base −y; camera y = base −x.
    r = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]).T
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    yaw = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    t = np.eye(4)
    t[:3, :3] = yaw @ r @ tilt
    t[:3, 3] = eye_m
    return t


def render_depth(
    t_base_cam: FloatArray,
    objects: list[Box | Cylinder],
    intr: CameraIntrinsics = INTRINSICS,
    table_z_m: float = 0.0,
    quantum_m: float = 0.0,
) -> FloatArray:
    """Depth image (H, W) [m] of the scene; ``quantum_m`` rounds like the sensor's z16 units."""
    u = np.arange(intr.width, dtype=np.float64)[None, :]
    v = np.arange(intr.height, dtype=np.float64)[:, None]
    ray_cam = np.stack(
        np.broadcast_arrays((u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u + v)),
        axis=-1,
    )
    # With the camera ray's z component 1, the ray parameter t is the depth itself.
    d = ray_cam @ t_base_cam[:3, :3].T
    o = t_base_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_best = np.where(d[..., 2] < 0, (table_z_m - o[2]) / d[..., 2], np.inf)
        for obj in objects:
            t_best = np.minimum(t_best, _hit(obj, o, d, table_z_m))
    depth = np.where(np.isfinite(t_best), t_best, 0.0)
    if quantum_m > 0:
        depth = np.round(depth / quantum_m) * quantum_m
    return depth


def _hit(obj: Box | Cylinder, o: FloatArray, d: FloatArray, z0: float) -> FloatArray:
    if isinstance(obj, Box):
        c, s = math.cos(obj.yaw_rad), math.sin(obj.yaw_rad)
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # base → box frame
        ol = rot @ (o - np.array([obj.x_m, obj.y_m, z0]))
        dl = d @ rot.T
        lo = np.array([-obj.size_x_m / 2, -obj.size_y_m / 2, 0.0])
        hi = np.array([obj.size_x_m / 2, obj.size_y_m / 2, obj.height_m])
        t1 = (lo - ol) / dl
        t2 = (hi - ol) / dl
        t_near = np.max(np.minimum(t1, t2), axis=-1)
        t_far = np.min(np.maximum(t1, t2), axis=-1)
        return np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
    r = obj.diameter_m / 2
    ox, oy = o[0] - obj.x_m, o[1] - obj.y_m
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    # Top cap.
    t_top = (z0 + obj.height_m - o[2]) / dz
    on_cap = (ox + t_top * dx) ** 2 + (oy + t_top * dy) ** 2 <= r * r
    t_cap = np.where(on_cap & (t_top > 0), t_top, np.inf)
    # Side wall: |(o + t d)_xy| = r, nearest root, within the height.
    a = dx * dx + dy * dy
    b = 2 * (ox * dx + oy * dy)
    cc = ox * ox + oy * oy - r * r
    disc = b * b - 4 * a * cc
    t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    z_side = o[2] + t_side * dz - z0
    side_ok = (disc >= 0) & (t_side > 0) & (z_side >= 0) & (z_side <= obj.height_m)
    return np.minimum(t_cap, np.where(side_ok, t_side, np.inf))
