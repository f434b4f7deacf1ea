"""The depth detector on synthetic images of known objects, and the calibration solver."""

from __future__ import annotations

import math

import numpy as np
import pytest

from riso_control.catalog import load_catalog
from riso_control.drivers.base import DeviceNotConnected
from riso_control.drivers.detection import (
    DepthObjectDetector,
    DepthSegmenter,
    DetectionParams,
    deproject_pixel,
    solve_rigid_transform,
    transform_points,
)
from tests.drivers.synthetic_depth import (
    INTRINSICS,
    Box,
    Cylinder,
    look_down_pose,
    render_depth,
)

pytest.importorskip("cv2", reason="OpenCV missing: pip install 'riso[realsense]'")
pytestmark = pytest.mark.realsense

SPECS = load_catalog()
SCENE: dict[str, Box | Cylinder] = {
    "Chocolate Syrup": Cylinder(0.52, 0.14, 0.072, 0.195),
    "Lego Tower": Box(0.40, -0.12, 0.032, 0.064, 0.096, yaw_rad=0.4),
    "Wooden Block": Box(0.55, -0.05, 0.025, 0.025, 0.025, yaw_rad=-0.3),
    "Toy Wheel (big)": Cylinder(0.36, 0.06, 0.055, 0.026),
    "Toy Propeller": Box(0.62, -0.16, 0.10, 0.018, 0.012, yaw_rad=1.1),
}


def _detect(
    t_base_cam: np.ndarray, params: DetectionParams, table_z_m: float = 0.0
) -> dict[str | None, object]:
    depth = render_depth(t_base_cam, list(SCENE.values()), table_z_m=table_z_m, quantum_m=0.0001)
    seg = DepthSegmenter(INTRINSICS, SPECS, params)
    return {d.name: d for d in seg.detect(depth, t_base_cam)}


@pytest.mark.parametrize(("eye_x_m", "tilt_rad"), [(0.47, 0.0), (0.30, 0.25)])
def test_known_objects_are_found_measured_and_named(eye_x_m: float, tilt_rad: float) -> None:
    # Straight down over the table, and from behind it looking forward (seeing the sides).
    pose = look_down_pose((eye_x_m, 0.0, 0.72), tilt_rad=tilt_rad)
    found = _detect(pose, DetectionParams())
    assert set(found) == set(SCENE)
    for name, truth in SCENE.items():
        det = found[name]
        assert det.centre_m[0] == pytest.approx(truth.x_m, abs=0.003), name  # type: ignore[attr-defined]
        assert det.centre_m[1] == pytest.approx(truth.y_m, abs=0.003), name  # type: ignore[attr-defined]
        assert det.height_m == pytest.approx(truth.height_m, abs=0.002), name  # type: ignore[attr-defined]
        assert det.centre_m[2] == pytest.approx(truth.height_m / 2, abs=0.002), name  # type: ignore[attr-defined]
        if isinstance(truth, Box):
            sides = sorted((det.size_x_m, det.size_y_m))  # type: ignore[attr-defined]
            assert sides == pytest.approx(sorted((truth.size_x_m, truth.size_y_m)), abs=0.003)


def test_box_yaw_is_recovered_modulo_symmetry() -> None:
    pose = look_down_pose((0.47, 0.0, 0.72))
    det = _detect(pose, DetectionParams())["Lego Tower"]
    yaw = det.yaw_rad if det.size_x_m > det.size_y_m else det.yaw_rad + math.pi / 2  # type: ignore[attr-defined]
    # The long side of the Lego Tower is its y side, at 0.4 + 90°; a rectangle repeats every 180°.
    err = (yaw - (0.4 + math.pi / 2) + math.pi / 2) % math.pi - math.pi / 2
    assert abs(err) < math.radians(2.0)


def test_table_plane_is_fitted_when_asked() -> None:
    # The table top is 12 mm higher than the calibration says; RANSAC finds it anyway.
    pose = look_down_pose((0.38, 0.0, 0.72), tilt_rad=0.15)
    depth = render_depth(pose, list(SCENE.values()), table_z_m=0.012, quantum_m=0.0001)
    seg = DepthSegmenter(INTRINSICS, SPECS, DetectionParams(fit_plane=True))
    found = {d.name: d for d in seg.detect(depth, pose)}
    assert seg.last_plane is not None
    assert seg.last_plane[1] == pytest.approx(-0.012, abs=0.001)
    assert set(found) == set(SCENE)
    assert found["Lego Tower"].height_m == pytest.approx(0.096, abs=0.002)


def test_an_object_cut_by_the_image_border_is_left_out() -> None:
    pose = look_down_pose((0.47, 0.0, 0.72))
    # The image reaches about 0.38 m to either side at this height.
    depth = render_depth(pose, [Box(0.5, 0.38, 0.05, 0.05, 0.05), SCENE["Wooden Block"]])
    assert [d.name for d in DepthSegmenter(INTRINSICS, SPECS).detect(depth, pose)] == [
        "Wooden Block"
    ]


def test_unknown_sizes_stay_unnamed() -> None:
    pose = look_down_pose((0.47, 0.0, 0.72))
    depth = render_depth(pose, [Box(0.5, 0.0, 0.15, 0.12, 0.05)])
    (det,) = DepthSegmenter(INTRINSICS, SPECS).detect(depth, pose)
    assert det.name is None and math.isinf(det.match_error_m)


def test_detector_protocol_wraps_a_depth_source() -> None:
    pose = look_down_pose((0.47, 0.0, 0.72))
    depth = render_depth(pose, [SCENE["Wooden Block"]])
    det = DepthObjectDetector(DepthSegmenter(INTRINSICS, SPECS), lambda: depth, lambda: pose)
    with pytest.raises(DeviceNotConnected):
        det.detect()
    with det:
        assert [d.name for d in det.detect()] == ["Wooden Block"]


def test_calibration_solver_recovers_the_camera_pose() -> None:
    rng = np.random.default_rng(3)
    truth = look_down_pose((0.47, 0.03, 0.72), tilt_rad=0.2, yaw_rad=0.1)
    # Four table markers and one on a 10 cm block, touched with the TCP (1 mm of noise each).
    base_pts = np.array(
        [[0.35, -0.2, 0.0], [0.65, -0.2, 0.0], [0.65, 0.2, 0.0], [0.35, 0.2, 0.0], [0.5, 0.0, 0.1]]
    )
    cam_pts = transform_points(np.linalg.inv(truth).astype(np.float64), base_pts)
    # The camera-side points come from clicking pixels in the depth image.
    clicked = []
    for p in cam_pts:
        u = INTRINSICS.fx * p[0] / p[2] + INTRINSICS.cx
        v = INTRINSICS.fy * p[1] / p[2] + INTRINSICS.cy
        clicked.append(deproject_pixel(u, v, p[2], INTRINSICS))
    touched = base_pts + rng.normal(0.0, 0.001, base_pts.shape)
    t, rms = solve_rigid_transform(np.array(clicked), touched)
    assert rms < 0.003  # about √3 × the 1 mm noise per axis
    assert np.allclose(t[:3, 3], truth[:3, 3], atol=0.004)
    assert np.allclose(t[:3, :3], truth[:3, :3], atol=0.01)
    assert np.linalg.det(t[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="collinear"):
        solve_rigid_transform(base_pts[:3] * [1, 0, 0], base_pts[:3] * [1, 0, 0])
