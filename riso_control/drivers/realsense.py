"""Intel RealSense glue: depth aligned to colour, in metres, with the aligned stream's intrinsics.

``pyrealsense2`` is imported in ``connect()`` (the ``realsense`` extra installs it). The detector
(``riso_control.drivers.detection``) does the geometry; this module only gets it frames.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from riso_control.catalog import ObjectSpec
from riso_control.drivers.base import (
    Detection,
    Device,
    DeviceError,
    DeviceNotConnected,
    ObjectDetector,
    import_sdk,
)
from riso_control.drivers.detection import (
    CameraIntrinsics,
    DepthSegmenter,
    DetectionParams,
    FloatArray,
    PoseSource,
)

log = logging.getLogger(__name__)


def _import_rs() -> Any:
    return import_sdk(
        "pyrealsense2", device="the RealSense camera", package="pyrealsense2", extra="realsense"
    )


def intrinsics_from_rs(rs_intrinsics: Any) -> CameraIntrinsics:
    """Our intrinsics from a ``pyrealsense2.intrinsics`` (distortion is ignored: the D4xx depth
    stream has none, and aligned depth takes the colour stream's, which is small)."""
    return CameraIntrinsics(
        width=int(rs_intrinsics.width),
        height=int(rs_intrinsics.height),
        fx=float(rs_intrinsics.fx),
        fy=float(rs_intrinsics.fy),
        cx=float(rs_intrinsics.ppx),
        cy=float(rs_intrinsics.ppy),
    )


class RealSenseCamera(Device):
    """A RealSense depth camera streaming depth aligned to its colour image.

    Args:
        serial: the camera's serial number (``rs-enumerate-devices``), or None for the only one.
        width, height, fps: the stream mode of both streams.
        intrinsics_override: use these instead of the factory calibration (after a re-calibration).
        frame_source: for tests and recordings: returns a frameset (a software device's syncer);
            with it, no pipeline is started.
        depth_scale_m: metres per depth unit when ``frame_source`` is given.
    """

    def __init__(
        self,
        serial: str | None = None,
        *,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        intrinsics_override: CameraIntrinsics | None = None,
        frame_source: Callable[[], Any] | None = None,
        depth_scale_m: float = 0.001,
        timeout_ms: int = 1000,
    ) -> None:
        self.name = f"RealSense {serial}" if serial else "RealSense camera"
        self.serial = serial
        self.width, self.height, self.fps = width, height, fps
        self.intrinsics_override = intrinsics_override
        self._frame_source = frame_source
        self.depth_scale_m = depth_scale_m
        self.timeout_ms = timeout_ms
        self._rs: Any = None
        self._pipeline: Any = None
        self._align: Any = None
        self.intrinsics: CameraIntrinsics | None = intrinsics_override

    def connect(self) -> None:
        """Start the streams (or attach to the frame source) and read the intrinsics.

        Raises:
            DeviceMissingSDK: pyrealsense2 is not installed.
            DeviceError: no such camera, or it does not stream.
        """
        if self._align is not None:
            return
        rs = _import_rs()
        self._rs = rs
        self._align = rs.align(rs.stream.color)
        if self._frame_source is None:
            pipeline = rs.pipeline()
            config = rs.config()
            if self.serial:
                config.enable_device(self.serial)
            config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
            config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
            try:
                profile = pipeline.start(config)
            except RuntimeError as exc:
                self._align = None
                which = f"serial {self.serial}" if self.serial else "any"
                raise DeviceError(f"{self.name}: cannot start ({which}): {exc}") from exc
            self._pipeline = pipeline
            self.depth_scale_m = float(profile.get_device().first_depth_sensor().get_depth_scale())
            self._frame_source = lambda: pipeline.wait_for_frames(self.timeout_ms)
        # The first frame gives the aligned stream's intrinsics and proves the camera streams.
        self.read_depth_m()

    def close(self) -> None:
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            except RuntimeError:
                log.debug("%s: stop failed", self.name, exc_info=True)
            self._pipeline = None
            self._frame_source = None
        self._align = None

    def read_depth_m(self) -> FloatArray:
        """The next depth image aligned to colour, shape (H, W) [m] (0 where there is no reading).

        Raises:
            DeviceError: no frame within the timeout.
        """
        if self._align is None or self._frame_source is None:
            raise DeviceNotConnected(f"{self.name} is not connected")
        try:
            frames = self._frame_source()
            aligned = self._align.process(frames)
            depth = aligned.get_depth_frame()
        except RuntimeError as exc:
            raise DeviceError(f"{self.name}: no frames: {exc}") from exc
        if not depth:
            raise DeviceError(f"{self.name}: frameset without a depth frame")
        if self.intrinsics_override is None:
            rs_intr = depth.profile.as_video_stream_profile().intrinsics
            self.intrinsics = intrinsics_from_rs(rs_intr)
        raw = np.asanyarray(depth.get_data())
        out: FloatArray = raw.astype(np.float64) * self.depth_scale_m
        return out


class RealSenseDetector(ObjectDetector):
    """The RealSense and the depth segmenter behind the ``ObjectDetector`` protocol.

    Args:
        camera: the camera (not yet connected).
        camera_pose: ``T_base_cam`` (4, 4) at capture time.
        specs: the catalog to name detections from.
    """

    def __init__(
        self,
        camera: RealSenseCamera,
        camera_pose: PoseSource,
        specs: tuple[ObjectSpec, ...] = (),
        params: DetectionParams | None = None,
    ) -> None:
        self.name = camera.name
        self.camera = camera
        self._camera_pose = camera_pose
        self._specs = specs
        self._params = params or DetectionParams()
        self._segmenter: DepthSegmenter | None = None

    def connect(self) -> None:
        self.camera.connect()
        assert self.camera.intrinsics is not None
        self._segmenter = DepthSegmenter(self.camera.intrinsics, self._specs, self._params)

    def close(self) -> None:
        self.camera.close()
        self._segmenter = None

    def detect(self) -> list[Detection]:
        if self._segmenter is None:
            raise DeviceNotConnected(f"{self.name} is not connected")
        depth = self.camera.read_depth_m()
        if self.camera.intrinsics is not None and self.camera.intrinsics != (
            self._segmenter.intrinsics
        ):
            self._segmenter = DepthSegmenter(self.camera.intrinsics, self._specs, self._params)
        return self._segmenter.detect(depth, self._camera_pose())
