"""A kinematic digital twin: planar base motion under task-level commands plus a ray-cast
RGB-D camera in a box-shaped room (numpy only).

It is what answers the SDK's services in ``dds_twin`` and what the ``sim`` controller uses
when the MuJoCo simulator is not wanted; ``robots.sim.SimController`` drives the real
simulator (``mobilevla.sim``) instead.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np

from ..types import CameraIntrinsics, Pose2D, TaskAction
from .preprocess import R_ROBOT_FROM_CAMERA


@dataclass
class TwinState:
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    omega: float = 0.0
    behavior: str = "stand"
    posture: str = "stand"  # stand | down | sit | crawl | unload | arm:<name>
    body_height: float = 0.32
    command_until: float = 0.0  # a velocity command is held until this sim time
    t: float = 0.0
    moves: int = 0
    log: list = field(default_factory=list)


class KinematicTwin:
    """Integrates (vx, vy, omega) in the robot frame; a command is held for ``hold_s``
    (the Go2 sport service holds a Move for about 1 s), then the base stops by itself."""

    def __init__(self, hold_s: float = 1.0, room_half_m: float = 5.0, camera_height_m: float = 0.3, image_size: int = 64):
        self.hold_s = hold_s
        self.room = room_half_m
        self.cam_h = camera_height_m
        self.state = TwinState()
        self.lock = threading.RLock()
        self.intrinsics = CameraIntrinsics.from_fov(image_size, image_size, 58.0)

    def command(self, vx: float, vy: float, omega: float, behavior: str = "locomotion", hold_s: float | None = None) -> None:
        with self.lock:
            s = self.state
            s.vx, s.vy, s.omega, s.behavior = float(vx), float(vy), float(omega), behavior
            s.command_until = s.t + (self.hold_s if hold_s is None else hold_s)
            s.moves += 1

    def halt(self) -> None:
        with self.lock:
            s = self.state
            s.vx = s.vy = s.omega = 0.0
            s.command_until = s.t

    def advance(self, dt: float) -> None:
        with self.lock:
            s = self.state
            if s.t >= s.command_until:
                s.vx = s.vy = s.omega = 0.0
            c, sn = math.cos(s.yaw), math.sin(s.yaw)
            nx = s.x + (c * s.vx - sn * s.vy) * dt
            ny = s.y + (sn * s.vx + c * s.vy) * dt
            lim = self.room - 0.25  # walls stop the base
            s.x, s.y = min(max(nx, -lim), lim), min(max(ny, -lim), lim)
            s.yaw = math.atan2(math.sin(s.yaw + s.omega * dt), math.cos(s.yaw + s.omega * dt))
            s.t += dt

    def step(self, action: TaskAction, dt: float) -> None:
        self.command(action.vx, action.vy, action.omega, action.behavior, hold_s=dt)
        self.advance(dt)

    def pose(self) -> Pose2D:
        with self.lock:
            return Pose2D(self.state.x, self.state.y, self.state.yaw)

    def render(self) -> tuple[np.ndarray, np.ndarray, CameraIntrinsics]:
        """Ray-cast RGB-D of the room from the current pose: floor, ceiling, four coloured walls."""
        K = self.intrinsics
        p = self.pose()
        v, u = np.indices((K.height, K.width), dtype=np.float64)
        dc = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1)  # camera frame, z = 1
        c, s = math.cos(p.yaw), math.sin(p.yaw)
        Rw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R_ROBOT_FROM_CAMERA
        d = dc @ Rw.T  # world directions (scaled so that camera-z = 1: t is the depth)
        o = np.array([p.x, p.y, self.cam_h])
        big = 1e9
        t = np.full(u.shape, big)
        color = np.zeros(u.shape + (3,), np.uint8)
        planes = [  # (axis, value, rgb)
            (2, 0.0, (120, 120, 120)),
            (2, 2.5, (230, 230, 230)),
            (0, self.room, (200, 60, 60)),
            (0, -self.room, (60, 200, 60)),
            (1, self.room, (60, 60, 200)),
            (1, -self.room, (200, 200, 60)),
        ]
        for axis, val, rgb in planes:
            with np.errstate(divide="ignore", invalid="ignore"):
                ti = (val - o[axis]) / d[..., axis]
            hit = (ti > 1e-6) & (ti < t)
            t = np.where(hit, ti, t)
            color[hit] = rgb
        depth = np.where(t < big, t, 0.0).astype(np.float32)
        # a little texture so that consecutive frames differ with motion
        shade = (128 + 60 * np.sin(3.0 * (o[0] + d[..., 0] * t) + 2.0 * (o[1] + d[..., 1] * t))).astype(np.int16)
        color = np.clip(color.astype(np.int16) * shade[..., None] // 160, 0, 255).astype(np.uint8)
        return color, depth, K
