"""RGB-D rendering and point clouds.

``RGBDCamera`` renders colour and depth in one OpenGL pass (one ``mjr_render`` then one
``mjr_readPixels`` for both buffers), which is about twice as fast on a CPU renderer as
``mujoco.Renderer``'s separate colour and depth passes. Headless: ``MUJOCO_GL`` defaults to
``egl`` and falls back to ``osmesa`` when EGL cannot start.

Depth is planar (z along the optical axis) in metres; pixels outside the sensor's valid range
are 0. ``depth_to_points`` back-projects with the pinhole intrinsics into the camera frame
(OpenCV: x right, y down, z forward) or, given the camera pose, the robot frame.
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from ..types import CameraIntrinsics

# MuJoCo camera axes (x right, y up, looking along -z) -> OpenCV camera axes (x right, y down, z forward)
MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


def _gl_backend() -> str:
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"
    return os.environ.get("MUJOCO_GL", "glfw")


def _make_context(backend: str, width: int, height: int):
    """An offscreen GL context for ``backend`` (egl | osmesa | glfw), created directly so that it
    works even when mujoco was imported before MUJOCO_GL was set."""
    errors = []
    order = [backend] + [b for b in ("egl", "osmesa") if b != backend]
    for b in order:
        try:
            if b == "egl":
                from mujoco.egl import GLContext
            elif b == "osmesa":
                from mujoco.osmesa import GLContext
            else:
                from mujoco.gl_context import GLContext
            return GLContext(width, height)
        except Exception as e:  # try the next backend
            errors.append(f"{b}: {e}")
    raise RuntimeError("cannot create an offscreen OpenGL context (" + "; ".join(errors) + "); install Mesa EGL or OSMesa")


class RGBDCamera:
    """Offscreen renderer for one model at one square-or-not resolution."""

    def __init__(self, model, width: int, height: int, *, shadows: bool = False, reflections: bool = False, max_geom: int = 4000, samples: int = 0):
        backend = _gl_backend()
        import mujoco

        self._mj = mujoco
        self.model = model
        self.width, self.height = int(width), int(height)
        self._gl = _make_context(backend, self.width, self.height)
        self._gl.make_current()
        self.scene = mujoco.MjvScene(model, maxgeom=max_geom)
        # the offscreen framebuffer is sized to this camera and not multisampled: on a CPU
        # renderer clearing and resolving a larger / MSAA buffer costs more than drawing the scene
        g, q = model.vis.global_, model.vis.quality
        saved = (g.offwidth, g.offheight, q.offsamples)
        g.offwidth, g.offheight, q.offsamples = self.width, self.height, samples
        try:
            self.ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
        finally:
            g.offwidth, g.offheight, q.offsamples = saved
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.ctx)
        self.ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self.rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self.option = mujoco.MjvOption()
        self.pert = mujoco.MjvPerturb()
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(shadows)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = bool(reflections)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        extent = model.stat.extent
        self._near = np.float32(model.vis.map.znear * extent)
        self._far = np.float32(model.vis.map.zfar * extent)
        self._rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._depth = np.empty((self.height, self.width), dtype=np.float32)

    def set_groups(self, groups: Sequence[int]) -> None:
        """Geom groups drawn (0..5)."""
        for g in range(6):
            self.option.geomgroup[g] = 1 if g in groups else 0

    def render(self, data, camera_id: int, depth: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """rgb uint8 [H, W, 3] and depth float32 [H, W] (metres, planar; far plane where nothing)."""
        mj = self._mj
        self._gl.make_current()
        self.cam.fixedcamid = int(camera_id)
        mj.mjv_updateScene(self.model, data, self.option, self.pert, self.cam, mj.mjtCatBit.mjCAT_ALL.value, self.scene)
        mj.mjr_render(self.rect, self.scene, self.ctx)
        mj.mjr_readPixels(self._rgb, self._depth if depth else None, self.rect, self.ctx)
        rgb = np.flipud(self._rgb).copy()
        if not depth:
            return rgb, None
        # reversed-Z perspective depth -> metres (as mujoco.Renderer does)
        f, n = self._far, self._near
        c = np.float32(-0.5) * (-(f + n) / (f - n)) - np.float32(0.5)
        d = np.float32(-0.5) * (-(np.float32(2) * f * n) / (f - n))
        z = d / (np.flipud(self._depth) + c)  # float32 is ample indoors (< 1 mm error at 10 m)
        return rgb, z.astype(np.float32, copy=False)

    def render_free(self, data, lookat, distance: float, azimuth: float, elevation: float) -> np.ndarray:
        """RGB from a free camera (pictures for people)."""
        mj = self._mj
        self._gl.make_current()
        cam = mj.MjvCamera()
        cam.type = mj.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = lookat
        cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
        mj.mjv_updateScene(self.model, data, self.option, self.pert, cam, mj.mjtCatBit.mjCAT_ALL.value, self.scene)
        mj.mjr_render(self.rect, self.scene, self.ctx)
        mj.mjr_readPixels(self._rgb, None, self.rect, self.ctx)
        return np.flipud(self._rgb).copy()

    def close(self) -> None:
        # GL objects are freed in whichever context is current: make this camera's own context
        # current first, or closing one env's camera deletes another env's framebuffer (several
        # envs in one process, e.g. lockstep evaluation, then render garbage after a reset)
        if getattr(self, "ctx", None) is not None:
            if getattr(self, "_gl", None) is not None:
                self._gl.make_current()
            self.ctx.free()
            self.ctx = None
        if getattr(self, "_gl", None) is not None:
            self._gl.free()
            self._gl = None

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass


def clip_depth(depth: np.ndarray, valid: tuple[float, float]) -> np.ndarray:
    """float32 [H, W]: 0 outside ``valid`` = (min, max) metres (the sensor's range)."""
    out = depth.astype(np.float32, copy=True)
    out[~((out >= valid[0]) & (out <= valid[1]))] = 0.0  # NaN compares False: invalid too
    return out


def depth_to_points(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    frame: str = "camera",
    cam_to_robot: np.ndarray | None = None,
    rgb: np.ndarray | None = None,
) -> np.ndarray:
    """Back-project valid (> 0) depth pixels.

    depth: float32 [H, W] metres (planar); returns float32 [M, 3] (or [M, 6] with ``rgb`` as
    0..1 colours), M = number of valid pixels, in row-major pixel order.
    frame: "camera" (OpenCV axes) or "robot" (needs ``cam_to_robot``, a 4x4 transform from
    the OpenCV camera frame to the robot frame).
    """
    if depth.ndim != 2 or depth.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depth must be [H, W] = {(intrinsics.height, intrinsics.width)}, got {depth.shape}")
    if frame not in ("camera", "robot"):
        raise ValueError(f"frame must be camera or robot, got {frame!r}")
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    x = (u - intrinsics.cx) / intrinsics.fx * z
    y = (v - intrinsics.cy) / intrinsics.fy * z
    pts = np.stack([x, y, z], axis=1)  # [M, 3] camera frame
    if frame == "robot":
        if cam_to_robot is None:
            raise ValueError("depth_to_points(frame='robot') needs cam_to_robot (4x4)")
        T = np.asarray(cam_to_robot, dtype=np.float64)
        pts = pts @ T[:3, :3].T + T[:3, 3]
    pts = pts.astype(np.float32)
    if rgb is not None:
        pts = np.concatenate([pts, rgb[v, u].astype(np.float32) / 255.0], axis=1)
    return pts


def sample_points(
    depth: np.ndarray, intrinsics: CameraIntrinsics, n: int, cam_to_robot: np.ndarray | None = None, rgb: np.ndarray | None = None
) -> np.ndarray:
    """``n`` points evenly spaced over the valid pixels (row-major order), back-projected; the
    same result as ``subsample(depth_to_points(...), n)`` but only ``n`` pixels are projected.
    float32 [n, 3] (or [n, 6] with ``rgb``); robot frame when ``cam_to_robot`` is given, else camera."""
    flat = depth.reshape(-1)
    valid = np.flatnonzero(flat > 0)
    m = len(valid)
    C = 6 if rgb is not None else 3
    if m == 0:
        return np.zeros((n, C), dtype=np.float32)
    pick = valid[np.linspace(0, m - 1, n).round().astype(np.int64)] if m >= n else valid[np.arange(n) % m]
    v, u = np.divmod(pick, depth.shape[1])
    z = flat[pick]
    pts = np.stack([(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], axis=1)
    if cam_to_robot is not None:
        T = np.asarray(cam_to_robot)
        pts = pts @ T[:3, :3].T + T[:3, 3]
    pts = pts.astype(np.float32)
    if rgb is not None:
        pts = np.concatenate([pts, rgb.reshape(-1, 3)[pick].astype(np.float32) / 255.0], axis=1)
    return pts


def subsample(points: np.ndarray, n: int) -> np.ndarray:
    """Exactly ``n`` rows, evenly spaced over the input order (deterministic); repeats rows when
    fewer than ``n``; zeros [n, C] when empty."""
    m = len(points)
    if m == 0:
        return np.zeros((n, points.shape[1] if points.ndim == 2 else 3), dtype=np.float32)
    idx = np.linspace(0, m - 1, n).round().astype(np.int64) if m >= n else np.arange(n) % m
    return points[idx]


def camera_to_robot(cam_xpos: np.ndarray, cam_xmat: np.ndarray, base_xy: Sequence[float], base_yaw: float) -> np.ndarray:
    """4x4 transform from the OpenCV camera frame to the robot frame (origin on the floor under the base)."""
    c, s = np.cos(base_yaw), np.sin(base_yaw)
    R_wr = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # robot -> world
    R_wc = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3) @ MJ_TO_CV  # cv camera -> world
    T = np.eye(4)
    T[:3, :3] = R_wr.T @ R_wc
    T[:3, 3] = R_wr.T @ (np.asarray(cam_xpos, dtype=np.float64) - np.array([base_xy[0], base_xy[1], 0.0]))
    return T


__all__ = ["RGBDCamera", "clip_depth", "depth_to_points", "sample_points", "subsample", "camera_to_robot", "MJ_TO_CV"]
