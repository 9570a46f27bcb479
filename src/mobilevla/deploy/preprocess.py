"""Robot-side preprocessing (numpy only): depth -> point cloud with the camera intrinsics,
resizing to the server's image size, point subsampling, RGB history.

Frames: the camera frame is OpenCV's (x right, y down, z forward); the robot frame is
x forward, y left, z up. ``robot_T_camera`` (4x4) places the camera on the robot.
"""

from __future__ import annotations

import numpy as np

from ..history import FrameHistory, check_frame_stride
from ..types import CameraIntrinsics, Observation

# camera axes (x right, y down, z forward) expressed in the robot frame (x fwd, y left, z up)
R_ROBOT_FROM_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_mount(height_m: float, pitch_down_rad: float = 0.0, forward_m: float = 0.0) -> np.ndarray:
    """``robot_T_camera`` for a camera ``height_m`` above the floor, pitched down by ``pitch_down_rad``."""
    c, s = np.cos(pitch_down_rad), np.sin(pitch_down_rad)
    pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # rotation about robot y (nose down)
    T = np.eye(4)
    T[:3, :3] = pitch @ R_ROBOT_FROM_CAMERA
    T[:3, 3] = [forward_m, 0.0, height_m]
    return T


def depth_to_points(
    depth: np.ndarray, intrinsics: CameraIntrinsics, robot_T_camera: np.ndarray | None = None, max_depth: float = 10.0
) -> np.ndarray:
    """Back-project a metric depth image [H, W] to float32 points [M, 3] (valid pixels only).

    Pixels with depth <= 0, non-finite, or beyond ``max_depth`` are dropped. Without
    ``robot_T_camera`` the points stay in the camera frame.
    """
    if depth.ndim != 2:
        raise ValueError(f"depth must be [H, W], got {depth.shape}")
    h, w = depth.shape
    if (w, h) != (intrinsics.width, intrinsics.height):
        # intrinsics for another resolution: scale them
        sx, sy = w / intrinsics.width, h / intrinsics.height
        fx, fy, cx, cy = intrinsics.fx * sx, intrinsics.fy * sy, intrinsics.cx * sx, intrinsics.cy * sy
    else:
        fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    v, u = np.indices((h, w), dtype=np.float32)
    z = depth.astype(np.float32)
    ok = np.isfinite(z) & (z > 0) & (z <= max_depth)
    z, u, v = z[ok], u[ok], v[ok]
    pts = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1)
    if robot_T_camera is not None:
        pts = pts @ robot_T_camera[:3, :3].T + robot_T_camera[:3, 3]
    return pts.astype(np.float32)


def subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Exactly ``n`` points: a random subset, or sampled with replacement when fewer; zeros if none."""
    m = len(points)
    if m == 0:
        return np.zeros((n, points.shape[1] if points.ndim == 2 else 3), np.float32)
    idx = rng.choice(m, size=n, replace=m < n)
    return points[idx]


def resize_nearest(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """Nearest-neighbour resize of [H, W] or [H, W, C] (depth must not be interpolated)."""
    H, W = img.shape[:2]
    if (H, W) == (h, w):
        return img
    ys = (np.arange(h) * H // h).astype(np.int64)
    xs = (np.arange(w) * W // w).astype(np.int64)
    return img[ys[:, None], xs[None, :]]


class Preprocessor:
    """Turns each raw sensor observation into what the server's ``observation_spec`` asks for.

    Keeps ``T`` RGB (and depth) frames, ``frame_stride`` decisions apart (``history.FrameHistory``),
    resizes to the expected size, and builds the point cloud from the newest depth frame when the
    spec wants points.
    """

    def __init__(self, spec: dict, robot_T_camera: np.ndarray | None = None, seed: int = 0, num_points: int = 0):
        self.spec = spec
        self.robot_T_camera = robot_T_camera
        self.rng = np.random.default_rng(seed)
        rgb = spec.get("rgb", {}).get("shape", [1, None, None, 3])
        self.T = rgb[0] if isinstance(rgb[0], int) else 1
        self.hw = (rgb[1], rgb[2]) if isinstance(rgb[1], int) and isinstance(rgb[2], int) else None
        pts = spec.get("points")
        self.num_points = num_points or (pts["shape"][0] if pts and isinstance(pts["shape"][0], int) else 0)
        self.point_channels = pts["shape"][1] if pts and isinstance(pts["shape"][1], int) else 3
        self.want_depth = "depth" in spec
        self.want_points = pts is not None
        # the frames are frame_stride decisions apart, as the data engine picks them (history.frame_steps)
        stride = spec.get("rgb", {}).get("frame_stride", 1)
        self._rgb = FrameHistory(self.T, check_frame_stride(stride, "observation_spec.rgb.frame_stride"))
        self._depth = FrameHistory(self.T, self._rgb.stride)

    def reset(self) -> None:
        self._rgb.reset()
        self._depth.reset()

    def __call__(self, obs: Observation) -> dict:
        rgb = obs.rgb[-1]
        depth = obs.depth[-1] if obs.depth is not None else None
        points = obs.points
        if self.want_points and points is None and depth is not None and obs.intrinsics is not None:
            points = depth_to_points(depth, obs.intrinsics, self.robot_T_camera)
            frame = "robot" if self.robot_T_camera is not None else "camera"
        else:
            frame = obs.points_frame
        if self.hw is not None:
            rgb = resize_nearest(rgb, *self.hw)
            if depth is not None:
                depth = resize_nearest(depth, *self.hw)
        self._rgb.push(rgb)  # the episode's first frame stands in for the steps before it
        self._depth.push(depth)
        wire: dict = {"rgb": np.stack(self._rgb.selected()).astype(np.uint8), "timestamp": float(obs.timestamp)}
        if self.want_depth and depth is not None:
            wire["depth"] = np.stack(self._depth.selected()).astype(np.float32)
        if self.want_points and points is not None:
            p = points[:, : self.point_channels] if points.shape[1] >= self.point_channels else np.pad(points, ((0, 0), (0, self.point_channels - points.shape[1])))
            if self.num_points:
                p = subsample(p, self.num_points, self.rng)
            wire["points"] = np.ascontiguousarray(p, dtype=np.float32)
            wire["points_frame"] = frame
        if obs.intrinsics is not None:
            wire["intrinsics"] = obs.intrinsics.to_dict()
        if obs.pose is not None:
            wire["pose"] = obs.pose.to_list()
        return wire
