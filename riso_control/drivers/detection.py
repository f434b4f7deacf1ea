"""Finding the objects on the table in an aligned depth image.

The pipeline, each step in metres and in the robot base frame (x forward, y left, z up):

1. Deproject every valid depth pixel with the pinhole intrinsics (fx, fy, cx, cy) into the camera
   frame (RealSense convention: x right, y down, z along the optical axis) and move it to the base
   frame with the extrinsic calibration ``T_base_cam`` (4×4).
2. The table plane: from the calibration (``z = table_z_m``), or fitted by RANSAC to the points
   when the camera or the table may have moved.
3. Pixels higher than ``min_height_m`` above the plane are "object" pixels; connected components
   in the image, each bigger than ``min_pixels`` and not cut by the image border, are objects.
4. Per object: its points projected onto the plane give the footprint (OpenCV's
   ``minAreaRect``: centre, sides, yaw) and the convex-hull area; the height is a high percentile
   of the heights above the plane (robust to a few flying pixels at the edges).
5. Each detection is matched by size to the catalog: footprint sides (sorted) and height.

No pixel-to-metre factor appears anywhere: the scale comes from depth and intrinsics.

Calibration (``solve_rigid_transform``): mark four or more points on the table (printed crosses,
spread over the working area, not collinear; a couple raised on a known block helps the fit).
For each, read its camera-frame position by clicking it in the aligned depth image
(``deproject_pixel``) and touch it with the gripper's TCP to read its base-frame position from the
arm. The least-squares rigid transform between the two sets (Kabsch/Umeyama without scale) is
``T_base_cam``; its RMS residual (a few millimetres is good) says how well it fits. For a camera on
the hand, store ``T_flange_cam = inv(T_base_flange at the capture pose) @ T_base_cam`` instead and
compose it with the arm's pose at each capture.

OpenCV is imported when a detector is built (the ``realsense`` extra installs it).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from riso_control.catalog import ObjectSpec
from riso_control.drivers.base import Detection, DeviceNotConnected, ObjectDetector, import_sdk

log = logging.getLogger(__name__)
FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the (depth-aligned) image [pixels]."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise ValueError("intrinsics need positive width, height, fx and fy")


@dataclass(frozen=True)
class DetectionParams:
    """Segmentation settings (metres, pixels)."""

    #: Points higher than this above the table belong to objects [m]. The study's washer is
    #: 3 mm tall: keep this below it, and above the depth noise at the working distance.
    min_height_m: float = 0.002
    #: Radius of the morphological closing that bridges holes in the object mask [pixels].
    close_px: int = 2
    #: Components smaller than this are noise [pixels].
    min_pixels: int = 30
    #: Percentile of the heights above the plane taken as an object's height.
    height_percentile: float = 98.0
    #: Fit the table plane with RANSAC instead of trusting ``table_z_m``.
    fit_plane: bool = False
    table_z_m: float = 0.0
    ransac_iterations: int = 200
    ransac_threshold_m: float = 0.003
    #: Only planes within this angle of horizontal are candidates for the table [rad].
    ransac_max_tilt_rad: float = math.radians(10.0)
    #: A detection matches a catalog object when the RMS of its size differences is below this.
    match_tolerance_m: float = 0.008
    #: Pixels beyond this range are ignored [m] (the far wall, the floor).
    max_depth_m: float = 2.0


def deproject(depth_m: FloatArray, intr: CameraIntrinsics) -> FloatArray:
    """Camera-frame points of a depth image, shape (H, W, 3) [m]; invalid depths give NaN.

    Args:
        depth_m: shape (H, W), depth along the optical axis [m]; 0 means no reading.
    """
    h, w = depth_m.shape
    u = np.arange(w, dtype=np.float64)[None, :]
    v = np.arange(h, dtype=np.float64)[:, None]
    z = np.where(depth_m > 0.0, depth_m, np.nan)
    pts = np.empty((h, w, 3))
    pts[..., 0] = (u - intr.cx) / intr.fx * z
    pts[..., 1] = (v - intr.cy) / intr.fy * z
    pts[..., 2] = z
    return pts


def deproject_pixel(u: float, v: float, depth_m: float, intr: CameraIntrinsics) -> FloatArray:
    """One pixel's camera-frame point, shape (3,) [m] (for the calibration's clicked markers)."""
    return np.array([(u - intr.cx) / intr.fx * depth_m, (v - intr.cy) / intr.fy * depth_m, depth_m])


def transform_points(t: FloatArray, pts: FloatArray) -> FloatArray:
    """Apply a 4×4 transform to points of shape (..., 3)."""
    out: FloatArray = pts @ t[:3, :3].T + t[:3, 3]
    return out


def solve_rigid_transform(src: FloatArray, dst: FloatArray) -> tuple[FloatArray, float]:
    """The rigid transform T (4×4) minimising Σ‖T·src_i − dst_i‖² (Kabsch/Umeyama, no scale).

    Args:
        src: shape (N, 3), e.g. marker positions in the camera frame [m].
        dst: shape (N, 3), the same markers in the base frame (touched with the TCP) [m].

    Returns:
        (T_dst_src, rms_residual_m).

    Raises:
        ValueError: fewer than 3 points, mismatched shapes, or (nearly) collinear points.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise ValueError("need two (N, 3) point sets with N ≥ 3")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, s, vt = np.linalg.svd(cov)
    if s[1] < 1e-9 * max(s[0], 1e-12):
        raise ValueError("calibration points are (nearly) collinear: spread them out")
    # The sign fix keeps a proper rotation (det = +1) when the best orthogonal map is a reflection.
    d = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(u @ vt)) or 1.0)])
    r = u @ d @ vt
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = mu_d - r @ mu_s
    rms = float(np.sqrt(np.mean(np.sum((transform_points(t, src) - dst) ** 2, axis=1))))
    return t, rms


def fit_table_plane(
    points: FloatArray, params: DetectionParams, rng: np.random.Generator | None = None
) -> tuple[FloatArray, float]:
    """RANSAC fit of the dominant near-horizontal plane n·p + d = 0, n pointing up (+z).

    Args:
        points: shape (N, 3), base frame [m], finite.

    Returns:
        (normal (3,), offset d [m]); the height of a point above the plane is n·p + d.

    Raises:
        ValueError: when no horizontal plane is found.
    """
    rng = rng or np.random.default_rng(0)
    if len(points) < 3:
        raise ValueError("too few points to fit the table plane")
    sample = points if len(points) <= 20000 else points[rng.choice(len(points), 20000, False)]
    best_n, best_d, best_count = np.array([0.0, 0.0, 1.0]), 0.0, -1
    cos_tilt = math.cos(params.ransac_max_tilt_rad)
    for _ in range(params.ransac_iterations):
        p0, p1, p2 = sample[rng.choice(len(sample), 3, replace=False)]
        n = np.cross(p1 - p0, p2 - p0)
        norm = float(np.linalg.norm(n))
        if norm < 1e-12:
            continue
        n /= norm
        if n[2] < 0.0:
            n = -n
        if n[2] < cos_tilt:
            continue
        d = -float(n @ p0)
        count = int(np.count_nonzero(np.abs(sample @ n + d) < params.ransac_threshold_m))
        # Ties go to the lower plane: the table is under the objects, never on top of them.
        if count > best_count or (count == best_count and d > best_d):
            best_n, best_d, best_count = n, d, count
    if best_count < 3:
        raise ValueError("no horizontal plane found in the depth image")
    # Refine on all inliers by least squares (the plane through their centroid).
    inl = sample[np.abs(sample @ best_n + best_d) < params.ransac_threshold_m]
    centroid = inl.mean(axis=0)
    _, _, vt = np.linalg.svd(inl - centroid, full_matrices=False)
    n = vt[2] if vt[2][2] > 0 else -vt[2]
    return n, -float(n @ centroid)


def _plane_basis(n: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two unit vectors spanning the plane, the first the base x axis projected onto it."""
    e1 = np.array([1.0, 0.0, 0.0]) - n[0] * n
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def _dims_of(spec: ObjectSpec) -> tuple[float, float, float]:
    if spec.shape == "box":
        a, b = sorted((spec.size_x_m, spec.size_y_m))
        return a, b, spec.height_m
    return spec.diameter_m, spec.diameter_m, spec.height_m


def match_to_catalog(
    detection: Detection, specs: Sequence[ObjectSpec], tolerance_m: float
) -> tuple[str | None, float]:
    """The catalog object whose footprint sides (sorted) and height best fit a detection.

    Returns:
        (name or None, RMS size difference [m]). None when nothing is within ``tolerance_m``.
    """
    short, long_ = sorted((detection.size_x_m, detection.size_y_m))
    measured = np.array([short, long_, detection.height_m])
    best: tuple[str | None, float] = (None, math.inf)
    for spec in specs:
        err = float(np.sqrt(np.mean((measured - np.array(_dims_of(spec))) ** 2)))
        if err < best[1]:
            best = (spec.name, err)
    if best[1] > tolerance_m:
        return None, best[1]
    return best


class DepthSegmenter:
    """Depth image → detections in the base frame (the algorithm, independent of the camera)."""

    def __init__(
        self,
        intrinsics: CameraIntrinsics,
        specs: Sequence[ObjectSpec] = (),
        params: DetectionParams = DetectionParams(),
    ) -> None:
        self._cv2: Any = import_sdk(
            "cv2", device="object detection", package="opencv-python-headless", extra="realsense"
        )
        self.intrinsics = intrinsics
        self.specs = tuple(specs)
        self.params = params
        self.last_plane: tuple[FloatArray, float] | None = None

    def detect(self, depth_m: FloatArray, t_base_cam: FloatArray) -> list[Detection]:
        """Detect the objects in one aligned depth image.

        Args:
            depth_m: shape (H, W) matching the intrinsics, depth along the optical axis [m]
                (0 = no reading).
            t_base_cam: shape (4, 4), the camera's pose in the base frame at capture time.
        """
        cv2 = self._cv2
        p = self.params
        intr = self.intrinsics
        if depth_m.shape != (intr.height, intr.width):
            raise ValueError(
                f"depth image is {depth_m.shape}, intrinsics say {(intr.height, intr.width)}"
            )
        depth = np.where(depth_m <= p.max_depth_m, depth_m, 0.0)
        pts = transform_points(t_base_cam, deproject(depth, intr))
        valid = np.isfinite(pts[..., 2])
        if p.fit_plane:
            n, d = fit_table_plane(pts[valid], p)
        else:
            n, d = np.array([0.0, 0.0, 1.0]), -p.table_z_m
        self.last_plane = (n, d)
        heights = np.where(valid, np.nan_to_num(pts @ n + d), 0.0)
        mask = (heights > p.min_height_m).astype(np.uint8)
        if p.close_px > 0:
            # Aligned depth has scattered holes (pixels with no reading); closing the mask keeps
            # an object in one piece. Only pixels with a reading contribute points below.
            ksize = 2 * p.close_px + 1
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (ksize, ksize))
            mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
        count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        e1, e2 = _plane_basis(n)
        out: list[Detection] = []
        for k in range(1, count):
            if stats[k, cv2.CC_STAT_AREA] < p.min_pixels:
                continue
            x0, y0 = stats[k, cv2.CC_STAT_LEFT], stats[k, cv2.CC_STAT_TOP]
            x1 = x0 + stats[k, cv2.CC_STAT_WIDTH]
            y1 = y0 + stats[k, cv2.CC_STAT_HEIGHT]
            if x0 == 0 or y0 == 0 or x1 == intr.width or y1 == intr.height:
                # Cut by the image border: its footprint and centre would be wrong, so it is
                # left out until the camera sees all of it.
                log.debug("object at the image border skipped")
                continue
            sel = (labels == k) & valid & (heights > p.min_height_m)
            obj_pts = pts[sel]
            obj_h = heights[sel]
            # Footprint: the points dropped onto the table, in plane coordinates [m].
            uv = np.stack([obj_pts @ e1, obj_pts @ e2], axis=1).astype(np.float32)
            (cu, cv), (w, h), angle_deg = cv2.minAreaRect(uv)
            hull_area = float(cv2.contourArea(cv2.convexHull(uv)))
            height = float(np.percentile(obj_h, p.height_percentile))
            # The plane point under the footprint centre, then up half the height.
            base_pt = cu * e1 + cv * e2 - d * n
            yaw = math.atan2(math.sin(math.radians(angle_deg)), math.cos(math.radians(angle_deg)))
            det = Detection(
                centre_m=base_pt + 0.5 * height * n,
                size_x_m=float(w),
                size_y_m=float(h),
                yaw_rad=yaw,
                height_m=height,
                area_m2=hull_area,
            )
            name, err = match_to_catalog(det, self.specs, p.match_tolerance_m)
            out.append(
                Detection(
                    centre_m=det.centre_m,
                    size_x_m=det.size_x_m,
                    size_y_m=det.size_y_m,
                    yaw_rad=det.yaw_rad,
                    height_m=det.height_m,
                    area_m2=det.area_m2,
                    name=name,
                    match_error_m=err if name is not None else math.inf,
                )
            )
        log.debug("detected %d objects", len(out))
        return out


DepthSource = Callable[[], FloatArray]
PoseSource = Callable[[], FloatArray]


class DepthObjectDetector(ObjectDetector):
    """``ObjectDetector`` over any aligned depth source (the RealSense, a recording, a test).

    Args:
        depth_source: returns the next depth image [m], shape (H, W).
        camera_pose: returns ``T_base_cam`` (4, 4) at capture time: a constant for a fixed camera,
            ``T_base_flange(q) @ T_flange_cam`` for one on the hand.
    """

    def __init__(
        self,
        segmenter: DepthSegmenter,
        depth_source: DepthSource,
        camera_pose: PoseSource,
        name: str = "depth object detector",
    ) -> None:
        self.name = name
        self.segmenter = segmenter
        self._depth_source = depth_source
        self._camera_pose = camera_pose
        self._connected = False

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def detect(self) -> list[Detection]:
        if not self._connected:
            raise DeviceNotConnected(f"{self.name} is not connected")
        return self.segmenter.detect(self._depth_source(), self._camera_pose())
