"""RGB-D sources for the real-robot controllers."""

from __future__ import annotations

import time

import numpy as np

from ...types import CameraIntrinsics
from .base import Camera


class TwinCamera(Camera):
    """The simulated robot's RGB-D camera: the frames the simulator twin (``dds_twin``)
    renders and publishes (``twin.write_frame``), with their intrinsics and the camera mount
    ``robot_T_camera`` the simulator reports. The robot-side stand-in for the RealSense when
    the robot is simulated."""

    def __init__(self, frames_path: str, wait_s: float = 30.0):
        from ..twin import read_frame

        self.frames_path = frames_path
        self._read = read_frame
        deadline = time.monotonic() + wait_s
        frame = read_frame(frames_path)
        while frame is None and time.monotonic() < deadline:
            time.sleep(0.05)
            frame = read_frame(frames_path)
        if frame is None:
            raise RuntimeError(f"no camera frame from the simulator twin at {frames_path} within {wait_s} s (is the twin running?)")
        self._last = frame
        self.robot_T_camera = np.asarray(frame.cam_to_robot, np.float64)
        self.reads = 0

    def read(self):
        frame = self._read(self.frames_path)
        if frame is not None:
            self._last = frame
            self.robot_T_camera = np.asarray(frame.cam_to_robot, np.float64)
        self.reads += 1
        return self._last.rgb, self._last.depth, self._last.intrinsics

    @property
    def last_frame(self):
        return self._last


class RealSenseCamera(Camera):
    """Intel RealSense (D435i on the paper's Go2) through ``pyrealsense2``, depth aligned to colour."""

    def __init__(self, width: int = 640, height: int = 480, fps: int = 30):
        try:
            import pyrealsense2 as rs
        except ImportError as e:  # pragma: no cover - needs the camera
            raise RuntimeError("RealSenseCamera needs pyrealsense2 (pip install pyrealsense2) on the robot") from e
        self._rs = rs
        self._pipe = rs.pipeline()
        cfg = rs.config()
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        profile = self._pipe.start(cfg)
        self._scale = profile.get_device().first_depth_sensor().get_depth_scale()
        self._align = rs.align(rs.stream.color)
        i = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.intrinsics = CameraIntrinsics(i.fx, i.fy, i.ppx, i.ppy, i.width, i.height)

    def read(self):  # pragma: no cover - needs the camera
        frames = self._align.process(self._pipe.wait_for_frames())
        rgb = np.asanyarray(frames.get_color_frame().get_data()).copy()
        depth = np.asanyarray(frames.get_depth_frame().get_data()).astype(np.float32) * self._scale
        return rgb, depth, self.intrinsics

    def close(self) -> None:  # pragma: no cover
        self._pipe.stop()
