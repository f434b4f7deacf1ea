"""The RealSense glue fed synthetic frames through pyrealsense2's software device."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from riso_control.catalog import load_catalog
from riso_control.drivers.realsense import RealSenseCamera, RealSenseDetector
from tests.drivers.synthetic_depth import INTRINSICS, Box, Cylinder, look_down_pose, render_depth

rs: Any = pytest.importorskip(
    "pyrealsense2", reason="pyrealsense2 missing: pip install 'riso[realsense]'"
)
pytest.importorskip("cv2", reason="OpenCV missing: pip install 'riso[realsense]'")
pytestmark = [pytest.mark.realsense, pytest.mark.timeout(60)]


class SoftwareCamera:
    """A software device with a z16 depth and an rgb8 colour stream sharing one pinhole model."""

    def __init__(self) -> None:
        w, h = INTRINSICS.width, INTRINSICS.height
        intr = rs.intrinsics()
        intr.width, intr.height = w, h
        intr.fx, intr.fy, intr.ppx, intr.ppy = (
            INTRINSICS.fx,
            INTRINSICS.fy,
            INTRINSICS.cx,
            INTRINSICS.cy,
        )
        intr.model = rs.distortion.none
        intr.coeffs = [0.0] * 5
        self.device = rs.software_device()
        self.depth_sensor = self.device.add_sensor("Depth")
        self.color_sensor = self.device.add_sensor("Color")
        self.depth_profile = self.depth_sensor.add_video_stream(
            self._stream(rs.stream.depth, 0, 2, rs.format.z16, intr)
        )
        self.color_profile = self.color_sensor.add_video_stream(
            self._stream(rs.stream.color, 1, 3, rs.format.rgb8, intr)
        )
        self.depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
        ext = rs.extrinsics()
        ext.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        ext.translation = [0.0, 0.0, 0.0]
        self.depth_profile.register_extrinsics_to(self.color_profile, ext)
        self.syncer = rs.syncer()
        self.depth_sensor.open(self.depth_profile)
        self.color_sensor.open(self.color_profile)
        self.depth_sensor.start(self.syncer)
        self.color_sensor.start(self.syncer)
        self.frame_number = 0
        # The SDK keeps pointers into these buffers: hold them for the device's lifetime.
        self._buffers: list[np.ndarray] = []

    @staticmethod
    def _stream(kind: Any, uid: int, bpp: int, fmt: Any, intr: Any) -> Any:
        s = rs.video_stream()
        s.type, s.index, s.uid = kind, 0, uid
        s.width, s.height, s.fps, s.bpp, s.fmt = intr.width, intr.height, 30, bpp, fmt
        s.intrinsics = intr
        return s

    def push(self, depth_m: np.ndarray) -> None:
        z16 = np.round(depth_m / 0.001).astype(np.uint16)
        rgb = np.zeros((*depth_m.shape, 3), np.uint8)
        self._buffers[:] = [z16, rgb]
        for sensor, profile, pixels, bpp in (
            (self.depth_sensor, self.depth_profile, z16, 2),
            (self.color_sensor, self.color_profile, rgb, 3),
        ):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = pixels, bpp, bpp * depth_m.shape[1]
            f.timestamp = self.frame_number * 33.3
            f.domain = rs.timestamp_domain.hardware_clock
            f.frame_number = self.frame_number
            f.profile = profile.as_video_stream_profile()
            sensor.on_video_frame(f)
        self.frame_number += 1

    def wait(self) -> Any:
        return self.syncer.wait_for_frames(2000)


def test_software_frames_reach_the_detector_in_metres_with_the_sdk_intrinsics() -> None:
    cam = SoftwareCamera()
    pose = look_down_pose((0.47, 0.0, 0.72))
    scene: list[Box | Cylinder] = [
        Cylinder(0.52, 0.14, 0.072, 0.195),
        Box(0.40, -0.12, 0.032, 0.064, 0.096, 0.4),
    ]
    depth = render_depth(pose, scene)

    def next_frameset() -> Any:
        # The syncer may hand out a lone first frame before it pairs depth with colour.
        for _ in range(5):
            cam.push(depth)
            frames = cam.wait()
            if frames.size() == 2:
                return frames
        raise AssertionError("the software device never produced a depth+colour frameset")

    camera = RealSenseCamera(frame_source=next_frameset, depth_scale_m=0.001)
    with RealSenseDetector(camera, lambda: pose, load_catalog()) as detector:
        assert camera.intrinsics == INTRINSICS
        found = {d.name: d for d in detector.detect()}
    assert set(found) == {"Chocolate Syrup", "Lego Tower"}
    # z16 in millimetres: positions within a few mm, heights within 3 mm.
    assert found["Lego Tower"].centre_m[:2] == pytest.approx([0.40, -0.12], abs=0.004)
    assert found["Chocolate Syrup"].height_m == pytest.approx(0.195, abs=0.003)
