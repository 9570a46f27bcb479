"""RGB-D sources for the real-robot controllers."""

from __future__ import annotations

from typing import Callable

import numpy as np

from ...types import CameraIntrinsics, Pose2D
from .base import Camera


class TwinCamera(Camera):
    """Renders the kinematic twin's room from a pose (e.g. the odometry the robot publishes
    over DDS): the robot-side stand-in for a camera when the robot is simulated."""

    def __init__(self, pose_fn: Callable[[], Pose2D | None], image_size: int = 64):
        from ..twin import KinematicTwin

        self._twin = KinematicTwin(image_size=image_size)
        self._pose_fn = pose_fn

    def read(self):
        p = self._pose_fn()
        if p is not None:
            s = self._twin.state
            s.x, s.y, s.yaw = p.x, p.y, p.yaw
        return self._twin.render()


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
