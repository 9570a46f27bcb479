"""The embodiment's low-level side in MuJoCo: base velocity servos, body height, arm joint
targets, carried objects, contacts. Skills (``skills.py``) and the Env drive it."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from ..types import Pose2D
from .robots import RobotSpec, arm_ik
from .scenes import Scene
from .world import WorldIndex, yaw_quat

DISCRETE_FORCE_SCALE = 6.0
CHUNK_S = 0.025  # base commands are re-rotated into the world frame every 25 ms


class RobotBody:
    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, idx: WorldIndex, robot: RobotSpec, scene: Scene):
        self.m, self.d, self.idx, self.robot, self.scene = model, data, idx, robot, scene
        self.held: str | None = None
        self.held_by: str | None = None  # "r" | "l" | "carry"
        self.z_target = robot.stand_z
        self.arm_target: dict[str, tuple[float, float, float]] = {}
        self.chunk = max(1, int(round(CHUNK_S / model.opt.timestep)))
        self._geom_object = {}
        for g in range(model.ngeom):
            name = model.geom(g).name
            if name.startswith(("col:", "vis:")):
                self._geom_object[g] = name[4:].split(":")[0]

    # ------------------------------------------------------------------ state
    def reset(self, pose: Pose2D, held: str | None = None) -> None:
        m, d, idx = self.m, self.d, self.idx
        mujoco.mj_resetData(m, d)
        d.qpos[idx.qpos_x], d.qpos[idx.qpos_y], d.qpos[idx.qpos_yaw] = pose.x, pose.y, pose.yaw
        self.z_target = self.robot.stand_z
        self.held, self.held_by = None, None
        for o in self.scene.objects:
            if o.object_id in idx.mocap:
                k = idx.mocap[o.object_id]
                d.mocap_pos[k] = o.position
                d.mocap_quat[k] = yaw_quat(o.yaw)
        if self.robot.arm is not None:
            for side in ("r", "l"):
                self.set_arm(side, self.robot.arm.rest)
                for q, v in zip(idx.arm_qpos[side], self.robot.arm.rest):
                    d.qpos[q] = v
        mujoco.mj_forward(m, d)
        if held is not None:
            if held not in idx.mocap:
                raise ValueError(f"held_object {held!r} is not a graspable object of scene {self.scene.scene_id}")
            if self.robot.arm is not None:
                carry = self.carry_arm_pose()
                if carry is not None:
                    self.set_arm("r", carry)
                    for q, v in zip(idx.arm_qpos["r"], carry):
                        d.qpos[q] = v
                    mujoco.mj_forward(m, d)
                self.attach(held, "r")
            else:
                self.attach(held, "carry")

    @property
    def pose(self) -> Pose2D:
        d, idx = self.d, self.idx
        yaw = math.remainder(float(d.qpos[idx.qpos_yaw]), 2 * math.pi)
        return Pose2D(float(d.qpos[idx.qpos_x]), float(d.qpos[idx.qpos_y]), yaw)

    @property
    def body_z(self) -> float:
        return self.robot.stand_z + float(self.d.qpos[self.idx.qpos_z])

    def hand_pos(self, side: str) -> np.ndarray:
        return self.d.site_xpos[self.idx.hand_site[side]].copy()

    def object_pos(self, object_id: str) -> np.ndarray:
        return self.d.mocap_pos[self.idx.mocap[object_id]].copy()

    # ------------------------------------------------------------------ commands
    def halt_base(self) -> None:
        """Zero the base's planar velocity and its velocity commands now (no physics runs)."""
        d, idx = self.d, self.idx
        for a in idx.dof_base[:3]:
            d.qvel[a] = 0.0
        d.ctrl[idx.act_x] = d.ctrl[idx.act_y] = d.ctrl[idx.act_yaw] = 0.0

    def set_arm(self, side: str, q: tuple[float, float, float]) -> None:
        self.arm_target[side] = tuple(q)
        for a, v in zip(self.idx.arm_act[side], q):
            self.d.ctrl[a] = v

    def shoulder_frame_target(self, side: str, world_xyz: np.ndarray) -> tuple[float, float, float]:
        """A world point in the shoulder frame (x fwd, y left, z up), from the live model."""
        b = self.m.body(f"{side}_shoulder").id
        p = self.d.xpos[b]
        pose = self.pose
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        dx, dy, dz = world_xyz - p
        return (c * dx + s * dy, -s * dx + c * dy, dz)

    def ik_world(self, side: str, world_xyz: np.ndarray):
        return arm_ik(self.robot.arm, self.shoulder_frame_target(side, world_xyz))

    def carry_arm_pose(self) -> tuple[float, float, float] | None:
        arm = self.robot.arm
        return arm_ik(arm, (0.30, 0.0, -0.12))

    def attach(self, object_id: str, by: str) -> None:
        self.held, self.held_by = object_id, by
        self._follow()

    def release_to(self, xyz: np.ndarray) -> str:
        oid = self.held
        k = self.idx.mocap[oid]
        self.d.mocap_pos[k] = xyz
        self.held, self.held_by = None, None
        return oid

    def _follow(self) -> None:
        if self.held is None:
            return
        k = self.idx.mocap[self.held]
        if self.held_by == "carry":
            site = self.idx.carry_site
            half = 0.5 * self.scene.object(self.held).size[2]
            self.d.mocap_pos[k] = self.d.site_xpos[site] + np.array([0.0, 0.0, half])
        else:
            self.d.mocap_pos[k] = self.d.site_xpos[self.idx.hand_site[self.held_by]]

    def run(self, vx: float, vy: float, omega: float, duration: float, target_pose: Pose2D | None = None) -> bool:
        """Hold the robot-frame velocity command for ``duration`` seconds of physics; with
        ``target_pose`` steer (P-control) to that pose instead (the discrete actions). Returns
        whether the robot's collision body touched an obstacle."""
        m, d, idx = self.m, self.d, self.idx
        d.ctrl[idx.act_z] = self.z_target - self.robot.stand_z
        n = max(1, int(round(duration / m.opt.timestep)))
        collided = False
        base_acts = [idx.act_x, idx.act_y, idx.act_yaw]
        if target_pose is not None:  # discrete moves: the acceleration limit is lifted (habitat teleports)
            saved = m.actuator_forcerange[base_acts].copy()
            m.actuator_forcerange[base_acts] = saved * DISCRETE_FORCE_SCALE
        done = 0
        while done < n:
            k = min(self.chunk, n - done)
            yaw = float(d.qpos[idx.qpos_yaw])
            if target_pose is not None:
                left = max((n - done) * m.opt.timestep, 1e-3)
                ex, ey = target_pose.x - d.qpos[idx.qpos_x], target_pose.y - d.qpos[idx.qpos_y]
                eyaw = math.remainder(target_pose.yaw - yaw, 2 * math.pi)
                gain = 1.0 / max(left, 0.05)
                wx, wy, w = ex * gain, ey * gain, eyaw * gain
            else:
                c, s = math.cos(yaw), math.sin(yaw)
                wx, wy, w = c * vx - s * vy, s * vx + c * vy, omega
            d.ctrl[idx.act_x], d.ctrl[idx.act_y], d.ctrl[idx.act_yaw] = wx, wy, w
            mujoco.mj_step(m, d, k)
            done += k
            self._follow()
            if not collided and d.ncon:
                g = d.contact.geom[: d.ncon]
                collided = bool(np.any(g == idx.robot_geom))
        if target_pose is not None:  # discrete actions end at rest
            m.actuator_forcerange[base_acts] = saved
            for a in idx.dof_base[:3]:
                d.qvel[a] = 0.0
            d.ctrl[idx.act_x] = d.ctrl[idx.act_y] = d.ctrl[idx.act_yaw] = 0.0
            mujoco.mj_forward(m, d)
            self._follow()
        return collided

    # ------------------------------------------------------------------ queries
    def surface_below(self, xyz: np.ndarray, exclude_held: bool = True) -> tuple[float, str | None]:
        """Height of the first surface straight below ``xyz`` and the object it belongs to (None: floor/wall)."""
        geomgroup = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)  # floors, walls, furniture visuals
        gid = np.array([-1], dtype=np.int32)
        dist = mujoco.mj_ray(self.m, self.d, np.asarray(xyz, dtype=np.float64), np.array([0.0, 0.0, -1.0]), geomgroup, 1, self.idx.trunk_body, gid)
        if dist < 0:
            return 0.0, None
        return float(xyz[2] - dist), self._geom_object.get(int(gid[0]))
