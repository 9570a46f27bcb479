"""The MuJoCo simulator (``mobilevla.sim``) as a real-time digital twin of a Go2 / G1.

``RealtimeTwin`` owns one ``MobileVLAEnv`` in its own thread (the thread that creates the
MuJoCo renderer is the only one that touches it) and steps it in real time at ``control_hz``:
velocity commands are held for ``hold_s`` of simulated time (the Go2 sport service holds a
``Move`` for about 1 s) and then the base stops by itself, like the real robot. Posture
commands map onto the simulator's skills (stand / sit / crawl / unload). The twin's RGB-D
camera is rendered by the simulator at ``camera_hz`` and published as a frame file
(``write_frame`` / ``read_frame``) that ``robots.cameras.TwinCamera`` reads on the robot side:
the simulated robot's own camera, with its intrinsics and its mount (``cam_to_robot``).

``dds_twin`` puts this behind the Unitree SDK's own RPC services; ``robots.sim.SimController``
drives the same simulator in lockstep instead (one decision = one control period).
"""

from __future__ import annotations

import math
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from ..types import CameraIntrinsics, Pose2D, TaskAction


# ---------------------------------------------------------------------- episodes
def default_episode(robot: str = "go2", scene_seed_index: int = 0, split: str = "val_unseen", max_rooms: int = 2,
                    max_steps: int = 500, seed: int = 0):
    """One sampled point-goal episode of the simulator, its start turned to face along the
    expert's reference path (so that "walk forward" first crosses free floor)."""
    from ..sim import sample_episodes

    eps = sample_episodes(split, scene_seed_index + 1, robot, n_scenes=scene_seed_index + 1, seed=seed,
                          scene_options={"max_rooms": max_rooms}, max_steps=max_steps)
    ep = eps[scene_seed_index]
    path = ep.reference_path or []
    for px, py in path[1:]:
        dx, dy = px - ep.start.x, py - ep.start.y
        if math.hypot(dx, dy) > 0.3:
            ep = replace(ep, start=Pose2D(ep.start.x, ep.start.y, math.atan2(dy, dx)))
            break
    return ep


def load_episode(path: str):
    from ..sim import EpisodeSpec

    with open(path, encoding="utf-8") as fh:
        return EpisodeSpec.from_json(fh.read())


# ---------------------------------------------------------------------- camera frames
def default_frames_path(robot: str, domain: int) -> str:
    """Where the twin of ``robot`` on DDS domain ``domain`` publishes its camera frames."""
    base = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else tempfile.gettempdir()
    return os.path.join(base, f"mobilevla-twin-{robot}-d{int(domain)}.npz")


def write_frame(path: str, rgb: np.ndarray, depth: np.ndarray, K: CameraIntrinsics, cam_to_robot: np.ndarray,
                pose: Pose2D, seq: int) -> None:
    """Atomically replace the frame file (readers see the old or the new frame, never half)."""
    tmp = f"{path}.{os.getpid()}.tmp.npz"
    np.savez(tmp, rgb=rgb, depth=depth, K=np.array([K.fx, K.fy, K.cx, K.cy, K.width, K.height], np.float64),
             cam_to_robot=np.asarray(cam_to_robot, np.float64), pose=np.array(pose.to_list(), np.float64),
             seq=np.int64(seq), wall_time=np.float64(time.time()))
    os.replace(tmp, path)


@dataclass
class Frame:
    rgb: np.ndarray  # uint8 [H, W, 3]
    depth: np.ndarray  # float32 [H, W] metres, 0 = invalid
    intrinsics: CameraIntrinsics
    cam_to_robot: np.ndarray  # 4x4
    pose: Pose2D
    seq: int
    wall_time: float


def read_frame(path: str) -> Frame | None:
    try:
        with np.load(path) as z:
            k = z["K"]
            return Frame(z["rgb"], z["depth"], CameraIntrinsics(float(k[0]), float(k[1]), float(k[2]), float(k[3]), int(k[4]), int(k[5])),
                         z["cam_to_robot"], Pose2D(*[float(v) for v in z["pose"]]), int(z["seq"]), float(z["wall_time"]))
    except (FileNotFoundError, OSError, ValueError, KeyError, EOFError):
        return None


# ---------------------------------------------------------------------- the twin
@dataclass
class TwinState:
    vx: float = 0.0  # commanded, robot frame
    vy: float = 0.0
    omega: float = 0.0
    command_until: float = 0.0  # simulated time until which the command is held
    posture: str = "stand"  # stand | down | sit | crawl | damp | unload | arm:<name> | ...
    unload_pending: bool = False
    t: float = 0.0  # simulated time
    pose: Pose2D = field(default_factory=lambda: Pose2D(0.0, 0.0, 0.0))
    vel_world: tuple[float, float] = (0.0, 0.0)
    yaw_rate: float = 0.0
    body_height: float = 0.0
    moves: int = 0
    ticks: int = 0
    frames: int = 0
    collided: bool = False
    skill: dict | None = None


SITTING = ("down", "sit", "damp", "zero_torque")


class RealtimeTwin:
    """The simulator stepped in real time in its own thread; every method is thread-safe
    (they only change the command; the simulation thread reads it each tick)."""

    def __init__(self, robot: str = "go2", episode: Any = None, hold_s: float = 1.0, control_hz: float = 50.0,
                 camera_hz: float = 10.0, image_size: int = 64, frames_path: str | None = None, posture: str = "stand",
                 on_tick: Callable[["RealtimeTwin"], None] | None = None):
        self.robot = robot
        self.episode = episode
        self.hold_s = hold_s
        self.dt = 1.0 / control_hz
        self.camera_dt = 1.0 / camera_hz if camera_hz > 0 else math.inf
        self.image_size = image_size
        self.frames_path = frames_path
        self.on_tick = on_tick
        self.state = TwinState(posture=posture)
        self.lock = threading.RLock()
        self.env = None
        self.error: BaseException | None = None
        self._ready = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ commands
    def command(self, vx: float, vy: float, omega: float, hold_s: float | None = None) -> None:
        with self.lock:
            s = self.state
            s.vx, s.vy, s.omega = float(vx), float(vy), float(omega)
            s.command_until = s.t + (self.hold_s if hold_s is None else hold_s)
            s.moves += 1

    def halt(self) -> None:
        with self.lock:
            s = self.state
            s.vx = s.vy = s.omega = 0.0
            s.command_until = s.t

    def set_posture(self, posture: str) -> None:
        with self.lock:
            self.halt()
            if posture == "unload" and self.state.posture != "unload":
                self.state.unload_pending = True
            self.state.posture = posture

    def pose(self) -> Pose2D:
        with self.lock:
            return self.state.pose

    def snapshot(self) -> TwinState:
        with self.lock:
            return replace(self.state)

    # ------------------------------------------------------------------ lifecycle
    def start(self, timeout_s: float = 60.0) -> "RealtimeTwin":
        self._thread = threading.Thread(target=self._run, name="twin-sim", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"the simulator twin did not start within {timeout_s} s")
        if self.error is not None:
            raise RuntimeError(f"the simulator twin failed to start: {self.error}") from self.error
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _action(self) -> TaskAction:
        s = self.state
        moving = s.t < s.command_until
        v = (s.vx, s.vy, s.omega) if moving else (0.0, 0.0, 0.0)
        if s.unload_pending:
            s.unload_pending = False
            return TaskAction(0.0, 0.0, 0.0, "unload")
        if s.posture == "crawl":
            return TaskAction(*v, "crawl")
        if s.posture in SITTING:
            return TaskAction(0.0, 0.0, 0.0, "sit")
        return TaskAction(*v, "locomotion")  # stand, unload (tilted), arm actions, other modes

    def _run(self) -> None:
        try:
            from ..sim import MobileVLAEnv, SimConfig

            ep = self.episode if self.episode is not None else default_episode(self.robot, max_steps=10**9)
            if ep.max_steps < 10**9:
                ep = replace(ep, max_steps=10**9)  # a twin runs until closed
            self.env = env = MobileVLAEnv(SimConfig(robot=ep.robot, image_size=self.image_size, control_period_s=self.dt,
                                                    physics_timestep_s=min(0.005, self.dt)))
            obs, info = env.reset(options={"episode": ep})
            self.episode = ep
            self._publish(obs, info, first=True)
        except BaseException as e:  # reported by start()
            self.error = e
            self._ready.set()
            return
        self._ready.set()
        next_frame = time.monotonic() + self.camera_dt
        t_next = time.monotonic()
        try:
            while not self._stop.is_set():
                t0 = time.monotonic()
                with self.lock:
                    action = self._action()
                render = t0 >= next_frame
                env.config.render = render  # render only the ticks whose frame is published
                obs, _r, _te, _tr, info = env.step(action)
                self._publish(obs, info, frame=render)
                if render:
                    next_frame = t0 + self.camera_dt
                if self.on_tick is not None:
                    self.on_tick(self)
                t_next += self.dt
                delay = t_next - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:
                    t_next = time.monotonic()  # fell behind (slow CPU): simulated time slows down, never jumps
        finally:
            env.close()

    def _publish(self, obs, info, first: bool = False, frame: bool | None = None) -> None:
        p: Pose2D = info["pose"]
        with self.lock:
            s = self.state
            if not first:
                s.t += self.dt
                dyaw = math.remainder(p.yaw - s.pose.yaw, 2 * math.pi)
                s.vel_world = ((p.x - s.pose.x) / self.dt, (p.y - s.pose.y) / self.dt)
                s.yaw_rate = dyaw / self.dt
                s.ticks += 1
            s.pose = p
            s.body_height = float(info["body_height_m"])
            s.collided = bool(info["collided"])
            s.skill = info["skill"]
        if (first or frame) and self.frames_path and obs.depth is not None:
            write_frame(self.frames_path, obs.rgb[-1], obs.depth[-1], obs.intrinsics, obs.extras["cam_to_robot"], p,
                        self.state.frames)
            with self.lock:
                self.state.frames += 1
