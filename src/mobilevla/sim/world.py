"""Scene + robot -> ``mujoco.MjSpec`` -> ``MjModel``.

Geom groups (what each camera shows):
  0 walls, floors, furniture visuals      1 small objects, G1 arms and hands
  2 robot body visuals (hidden from the robot's own camera)
  3 furniture collision boxes (never drawn)   4 the ceiling (drawn for the ego camera only)

Collision bits: static obstacles contype=1/conaffinity=0, robot collision capsule
contype=0/conaffinity=1, everything else 0/0; so only robot-vs-obstacle contacts exist.
Small objects are mocap bodies (no joints): grasping attaches them to a hand site, placing
and dropping put them on the surface found by a ray cast straight down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from .robots import RobotSpec
from .scenes import CEILING_HEIGHT, FLOOR_RGBA, Scene, SceneObject, rgba

G_WORLD, G_SMALL, G_ROBOT, G_COLLISION, G_CEILING = 0, 1, 2, 3, 4
_BOX, _CYL, _SPH, _CAP = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE
_SPECULAR = {"wood": 0.15, "metal": 0.6, "fabric": 0.02, "plastic": 0.35}
ARM_JOINTS = ("yaw", "pitch", "elbow")
YAW_ARMATURE = 50.0  # kg m^2 on the base yaw joint


@dataclass
class WorldIndex:
    """Ids into the compiled model, resolved once."""

    qpos_x: int
    qpos_y: int
    qpos_yaw: int
    qpos_z: int
    dof_base: tuple[int, int, int, int]  # x, y, yaw, z velocity addresses
    act_x: int
    act_y: int
    act_yaw: int
    act_z: int
    arm_act: dict[str, tuple[int, int, int]]  # "r"/"l" -> actuator ids (yaw, pitch, elbow)
    arm_qpos: dict[str, tuple[int, int, int]]
    hand_site: dict[str, int]
    carry_site: int
    ego_cam: int
    chase_cam: int
    robot_body_ids: frozenset[int]
    robot_geom: int
    trunk_body: int
    mocap: dict[str, int]  # small object id -> mocap index
    mocap_body: dict[str, int]


def yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _mat_quat(R: np.ndarray) -> list[float]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=np.float64).reshape(9))
    return q.tolist()


def camera_quat(pitch_deg: float) -> list[float]:
    """MuJoCo camera (looks along -z, y up) facing the body's +x, tilted down by ``pitch_deg``."""
    R0 = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # columns: cam x, y, z in body
    t = math.radians(pitch_deg)
    Ry = np.array([[math.cos(t), 0, math.sin(t)], [0, 1, 0], [-math.sin(t), 0, math.cos(t)]])
    return _mat_quat(Ry @ R0)


class _Materials:
    def __init__(self, spec: mujoco.MjSpec):
        self.spec, self.names = spec, set()

    def get(self, color: str, material: str) -> str:
        name = f"{color}_{material}"
        if name not in self.names:
            m = self.spec.add_material()
            m.name = name
            m.rgba = list(rgba(color))
            m.specular = _SPECULAR.get(material, 0.2)
            m.shininess = 0.3 if material == "metal" else 0.1
            m.reflectance = 0.0
            self.names.add(name)
        return name


def _geom(body, type_, size, pos, *, rgba_=None, material=None, quat=None, group=G_WORLD, contype=0, conaffinity=0):
    g = body.add_geom()
    g.type = type_
    g.size = list(size) + [0.0] * (3 - len(size))
    g.pos = list(pos)
    if quat is not None:
        g.quat = list(quat)
    if material is not None:
        g.material = material
    elif rgba_ is not None:
        g.rgba = list(rgba_)
    g.group, g.contype, g.conaffinity = group, contype, conaffinity
    return g


def _furniture_parts(o: SceneObject) -> list[tuple[int, tuple, tuple, str | None]]:
    """Visual primitives of one piece in its own frame (origin at the floor under its centre,
    +y = front): (type, half sizes, position, colour override)."""
    L, D, H = o.size
    l, d = L / 2, D / 2
    c = o.category
    leg = 0.03
    if c in ("table", "coffee_table", "desk"):
        t = 0.04
        parts = [(_BOX, (l, d, t / 2), (0, 0, H - t / 2), None)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append((_BOX, (leg, leg, (H - t) / 2), (sx * (l - 0.05), sy * (d - 0.05), (H - t) / 2), None))
        return parts
    if c == "chair":
        seat = 0.45
        parts = [(_BOX, (l, d, 0.025), (0, 0, seat), None), (_BOX, (l, 0.025, (H - seat) / 2), (0, -d + 0.025, (seat + H) / 2), None)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append((_BOX, (0.02, 0.02, seat / 2), (sx * (l - 0.03), sy * (d - 0.03), seat / 2), None))
        return parts
    if c in ("sofa", "armchair"):
        seat = 0.42
        return [
            (_BOX, (l, d, seat / 2), (0, 0, seat / 2), None),
            (_BOX, (l, 0.1, (H - seat) / 2), (0, -d + 0.1, (seat + H) / 2), None),
            (_BOX, (0.08, d, 0.1), (-l + 0.08, 0, seat + 0.1), None),
            (_BOX, (0.08, d, 0.1), (l - 0.08, 0, seat + 0.1), None),
        ]
    if c == "bed":
        return [
            (_BOX, (l, d, 0.15), (0, 0, 0.15), "brown"),
            (_BOX, (l - 0.02, d - 0.02, (H - 0.3) / 2), (0, 0, 0.3 + (H - 0.3) / 2), None),
            (_BOX, (l, 0.04, 0.5), (0, -d + 0.04, 0.5), "brown"),
            (_BOX, (0.25, 0.18, 0.06), (-l / 2, -d + 0.3, H + 0.05), "white"),
        ]
    if c == "shelf":
        parts = [(_BOX, (0.02, d, H / 2), (-l + 0.02, 0, H / 2), None), (_BOX, (0.02, d, H / 2), (l - 0.02, 0, H / 2), None),
                 (_BOX, (l, 0.01, H / 2), (0, -d + 0.01, H / 2), None)]
        for h in list(o.surfaces) + [0.02, H - 0.02]:
            parts.append((_BOX, (l, d, 0.015), (0, 0, h - 0.015), None))
        return parts
    if c == "tv":
        stand = 0.5
        return [(_BOX, (l, d, stand / 2), (0, 0, stand / 2), "brown"), (_BOX, (l * 0.9, 0.03, (H - stand) / 2), (0, -d + 0.1, stand + (H - stand) / 2), "black"),
                (_BOX, (l * 0.86, 0.005, (H - stand) / 2 * 0.9), (0, -d + 0.135, stand + (H - stand) / 2), "blue")]
    if c == "plant":
        pot = 0.35 * H
        return [(_CYL, (l * 0.6, pot / 2), (0, 0, pot / 2), "brown"), (_SPH, (l,), (0, 0, pot + (H - pot) / 2), None),
                (_SPH, (l * 0.7,), (0.05, 0.05, H - l * 0.6), None)]
    if c == "lamp":
        return [(_CYL, (l * 0.6, 0.02), (0, 0, 0.02), None), (_CYL, (0.015, H / 2), (0, 0, H / 2), "gray"), (_CYL, (l * 0.7, 0.12), (0, 0, H - 0.12), None)]
    if c == "toilet":
        return [(_BOX, (l * 0.8, d * 0.6, 0.2), (0, 0.1, 0.2), None), (_CYL, (l, 0.05), (0, 0.1, 0.42), None), (_BOX, (l, 0.1, H / 2), (0, -d + 0.1, H / 2), None)]
    if c in ("sink", "cabinet", "counter", "nightstand"):
        parts = [(_BOX, (l, d, H / 2 - 0.02), (0, 0, H / 2 - 0.02), None), (_BOX, (l + 0.01, d + 0.01, 0.02), (0, 0, H - 0.02), "gray" if c == "counter" else None)]
        parts.append((_BOX, (0.06, 0.01, 0.01), (0, d + 0.01, H * 0.75), "gray"))
        return parts
    if c == "fridge":
        return [(_BOX, (l, d, H / 2), (0, 0, H / 2), None), (_BOX, (0.01, 0.015, 0.2), (l - 0.08, d + 0.015, H * 0.6), "gray")]
    if c == "wardrobe":
        return [(_BOX, (l, d, H / 2), (0, 0, H / 2), None), (_BOX, (0.005, 0.005, H / 2 - 0.05), (0, d + 0.005, H / 2), "black")]
    if c == "bin" or c == "stool":
        return [(_CYL, (l, H / 2), (0, 0, H / 2), None)]
    if c == "bar":
        return [(_BOX, (l, d, H / 2), (0, 0, 0), None)]  # bars are positioned by their centre
    if o.shape == "cylinder":
        return [(_CYL, (l, H / 2), (0, 0, H / 2), None)]
    if o.shape == "sphere":
        return [(_SPH, (l,), (0, 0, H / 2), None)]
    return [(_BOX, (l, d, H / 2), (0, 0, H / 2), None)]


def _add_static_object(wb, o: SceneObject, mats: _Materials) -> None:
    c, s = math.cos(o.yaw), math.sin(o.yaw)
    q = yaw_quat(o.yaw)
    base = np.array([o.position[0], o.position[1], o.position[2] if o.kind == "bar" else o.z_min])
    mat = mats.get(o.color, o.material)
    for k, (type_, half, p, col) in enumerate(_furniture_parts(o)):
        wp = base + np.array([c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]])
        _geom(wb, type_, half, wp, material=mats.get(col, o.material) if col else mat, quat=q).name = f"vis:{o.object_id}:{k}"
    if o.collides:
        # one collision box over the footprint, from the object's bottom to its top
        fp = o.footprint()
        _geom(wb, _BOX, ((fp[2] - fp[0]) / 2, (fp[3] - fp[1]) / 2, o.size[2] / 2), ((fp[0] + fp[2]) / 2, (fp[1] + fp[3]) / 2, o.position[2]),
              rgba_=(1, 0, 0, 0.3), group=G_COLLISION, contype=1, conaffinity=0).name = f"col:{o.object_id}"


def _add_small_object(wb, o: SceneObject, mats: _Materials):
    b = wb.add_body()
    b.name = f"obj:{o.object_id}"
    b.mocap = True
    b.pos = list(o.position)
    b.quat = yaw_quat(o.yaw)
    l, d, h = (v / 2 for v in o.size)
    mat = mats.get(o.color, o.material)
    if o.shape == "cylinder":
        _geom(b, _CYL, (l, h), (0, 0, 0), material=mat, group=G_SMALL)
        if o.category == "bottle":
            _geom(b, _CYL, (l * 0.4, 0.03), (0, 0, h + 0.03), material=mat, group=G_SMALL)
    elif o.shape == "sphere":
        _geom(b, _SPH, (l,), (0, 0, 0), material=mat, group=G_SMALL)
    else:
        _geom(b, _BOX, (l, d, h), (0, 0, 0), material=mat, group=G_SMALL)
    return b


def _add_robot(spec: mujoco.MjSpec, robot: RobotSpec, mats: _Materials) -> None:
    wb = spec.worldbody
    base = wb.add_body()
    base.name = "robot_base"
    base.pos = [0, 0, 0]
    base.mass = 1.0
    base.inertia = [0.1, 0.1, 0.1]
    for name, axis, type_ in (("base_x", (1, 0, 0), mujoco.mjtJoint.mjJNT_SLIDE), ("base_y", (0, 1, 0), mujoco.mjtJoint.mjJNT_SLIDE),
                              ("base_yaw", (0, 0, 1), mujoco.mjtJoint.mjJNT_HINGE)):
        j = base.add_joint()
        j.name, j.type, j.axis = name, type_, list(axis)
        # a large yaw armature: contact torques barely turn the base (VLN-CE's agent does not spin on walls)
        j.armature = YAW_ARMATURE if name == "base_yaw" else 0.0
    trunk = base.add_body()
    trunk.name = "robot_trunk"
    trunk.pos = [0, 0, robot.stand_z]
    trunk.mass = robot.mass_kg - 1.0
    trunk.inertia = [0.05 * robot.mass_kg, 0.05 * robot.mass_kg, 0.05 * robot.mass_kg]
    jz = trunk.add_joint()
    jz.name, jz.type, jz.axis = "base_z", mujoco.mjtJoint.mjJNT_SLIDE, [0, 0, 1]
    low = min(robot.sit_z, robot.crawl_z or robot.sit_z) - robot.stand_z - 0.02
    jz.range = [low, 0.02]
    jz.limited = True
    # collision capsule: frictionless (condim 1) so the robot slides along what blocks it
    g = trunk.add_geom()
    g.name = "robot_collision"
    g.type = _CAP
    g.size = [robot.collision_radius, robot.collision_half_length, 0]
    if robot.collision == "capsule_x":
        g.quat = _mat_quat(np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]]))  # capsule z axis -> body x
    g.contype, g.conaffinity, g.condim, g.group = 0, 1, 1, G_COLLISION
    g.priority = 1  # its condim (1 = frictionless) wins over the obstacle's
    g.solref = [0.01, 1.0]
    g.solimp = [0.95, 0.99, 0.001, 0.5, 2.0]
    g.rgba = [0, 1, 0, 0.2]
    _robot_visuals(trunk, robot, mats)
    cam = trunk.add_camera()
    cam.name = "ego"
    cam.pos = list(robot.camera_pos)
    cam.quat = camera_quat(robot.camera_pitch_deg)
    cam.fovy = robot.vfov_deg
    chase = base.add_camera()
    chase.name = "chase"
    # a fixed model camera for direct use; env.render_view("chase") places its eye dynamically inside the room
    chase.pos = [-1.3, -0.3, 1.3]
    chase.quat = _mat_quat(_look_at(np.array([-1.3, -0.3, 1.3]), np.array([0.4, 0.0, 0.3])))
    chase.fovy = 60.0
    s = trunk.add_site()
    s.name = "carry"
    s.pos = list(robot.carry_pos)
    s.size = [0.01, 0, 0]
    s.group = 5
    # base actuators: velocity servos, force-limited (the base accelerates like a real one)
    m = robot.mass_kg
    I = YAW_ARMATURE + 0.05 * m
    for jn, kv, f in (("base_x", m / 0.03, m * robot.accel_limit), ("base_y", m / 0.03, m * robot.accel_limit),
                      ("base_yaw", I / 0.03, I * robot.yaw_accel_limit)):
        a = spec.add_actuator()
        a.name = f"act_{jn[5:]}"
        a.target = jn
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
        a.set_to_velocity(kv=kv)
        a.forcelimited = True
        a.forcerange = [-f, f]
    a = spec.add_actuator()
    a.name = "act_z"
    a.target = "base_z"
    a.trntype = mujoco.mjtTrn.mjTRN_JOINT
    a.set_to_position(kp=m * 400.0, kv=m * 40.0)
    if robot.arm is not None:
        for side, sy in (("r", 1.0), ("l", -1.0)):
            _add_arm(spec, trunk, robot, side, sy, mats)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    f = target - eye
    f /= np.linalg.norm(f)
    right = np.cross(f, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    return np.stack([right, up, -f], axis=1)


def _robot_visuals(trunk, robot: RobotSpec, mats: _Materials) -> None:
    body = mats.get("gray", "metal")
    dark = mats.get("black", "plastic")
    if robot.name == "go2":
        z = -robot.stand_z  # trunk frame: floor is at z = -stand_z when standing
        _geom(trunk, _BOX, (0.19, 0.095, 0.055), (0, 0, 0.07), material=body, group=G_ROBOT)
        _geom(trunk, _BOX, (0.05, 0.07, 0.045), (0.24, 0, 0.06), material=dark, group=G_ROBOT)
        for sx in (-1, 1):
            for sy in (-1, 1):
                x, y = sx * 0.19, sy * 0.12
                _geom(trunk, _CAP, (0.025,), (0, 0, 0), group=G_ROBOT, material=body).fromto = [x, y, 0.04, x + 0.04, y, z + 0.17]
                _geom(trunk, _CAP, (0.02,), (0, 0, 0), group=G_ROBOT, material=dark).fromto = [x + 0.04, y, z + 0.17, x - 0.02, y, z + 0.02]
    else:
        z = -robot.stand_z
        _geom(trunk, _BOX, (0.09, 0.15, 0.17), (0, 0, 0.2), material=body, group=G_ROBOT)
        _geom(trunk, _SPH, (0.09,), (0.0, 0, 0.5), material=dark, group=G_ROBOT)
        _geom(trunk, _BOX, (0.08, 0.12, 0.06), (0, 0, -0.02), material=body, group=G_ROBOT)
        for sy in (-1, 1):
            _geom(trunk, _CAP, (0.05,), (0, 0, 0), material=body, group=G_ROBOT).fromto = [0, sy * 0.08, -0.05, 0, sy * 0.09, z + 0.35]
            _geom(trunk, _CAP, (0.045,), (0, 0, 0), material=dark, group=G_ROBOT).fromto = [0, sy * 0.09, z + 0.35, 0, sy * 0.09, z + 0.06]
            _geom(trunk, _BOX, (0.1, 0.05, 0.03), (0.04, sy * 0.09, z + 0.03), material=dark, group=G_ROBOT)


def _add_arm(spec, trunk, robot: RobotSpec, side: str, sy: float, mats: _Materials) -> None:
    arm = robot.arm
    sx_, sy_, sz_ = arm.shoulder
    shoulder = trunk.add_body()
    shoulder.name = f"{side}_shoulder"
    shoulder.pos = [sx_, sy * sy_, sz_]
    shoulder.mass, shoulder.inertia = 0.5, [0.002, 0.002, 0.002]
    upper = shoulder.add_body()
    upper.name = f"{side}_upper"
    upper.mass, upper.inertia = 1.0, [0.01, 0.01, 0.01]
    fore = upper.add_body()
    fore.name = f"{side}_fore"
    fore.pos = [arm.upper_m, 0, 0]
    fore.mass, fore.inertia = 0.8, [0.01, 0.01, 0.01]
    ranges = {"yaw": arm.yaw_range, "pitch": arm.pitch_range, "elbow": arm.elbow_range}
    for body, jn, axis in ((shoulder, "yaw", (0, 0, 1)), (upper, "pitch", (0, 1, 0)), (fore, "elbow", (0, 1, 0))):
        j = body.add_joint()
        j.name, j.type, j.axis = f"{side}_{jn}", mujoco.mjtJoint.mjJNT_HINGE, list(axis)
        j.range, j.limited = list(ranges[jn]), True
        j.damping = [0.5, 0.0, 0.0]
    mat = mats.get("gray", "metal")
    _geom(upper, _CAP, (0.035,), (0, 0, 0), material=mat, group=G_SMALL).fromto = [0, 0, 0, arm.upper_m, 0, 0]
    _geom(fore, _CAP, (0.03,), (0, 0, 0), material=mat, group=G_SMALL).fromto = [0, 0, 0, arm.fore_m - 0.06, 0, 0]
    dark = mats.get("black", "plastic")
    _geom(fore, _BOX, (0.045, 0.02, 0.04), (arm.fore_m - 0.03, 0, 0), material=dark, group=G_SMALL)
    site = fore.add_site()
    site.name = f"hand_{side}"
    site.pos = [arm.fore_m, 0, 0]
    site.size = [0.01, 0, 0]
    site.group = 5
    for jn in ARM_JOINTS:
        a = spec.add_actuator()
        a.name = f"act_{side}_{jn}"
        a.target = f"{side}_{jn}"
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
        a.set_to_position(kp=200.0, kv=20.0)


def build_spec(scene: Scene, robot: RobotSpec, *, timestep: float = 0.005, offscreen: int = 640) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.modelname = f"{scene.scene_id}_{robot.name}"
    spec.compiler.degree = False  # joint ranges in radians
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE  # masses as specified, not from visuals
    spec.option.timestep = timestep
    spec.option.gravity = [0.0, 0.0, 0.0]  # base and arms are servo-driven; small objects are mocap
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.global_.offwidth = max(offscreen, 640)
    spec.visual.global_.offheight = max(offscreen, 640)
    spec.visual.quality.shadowsize = 0
    spec.visual.map.znear = 0.005
    spec.visual.map.zfar = 10.0
    spec.stat.extent = 10.0  # fixes near = 0.05 m and far = 100 m independent of the scene size
    spec.stat.center = [0, 0, 1]
    spec.visual.headlight.ambient = [0.45, 0.45, 0.45]
    spec.visual.headlight.diffuse = [0.45, 0.45, 0.45]
    spec.visual.headlight.specular = [0.05, 0.05, 0.05]
    mats = _Materials(spec)
    wb = spec.worldbody
    x0, y0, x1, y1 = scene.bounds
    light = wb.add_light()
    light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    light.dir = [0.3, 0.2, -1.0]
    light.pos = [(x0 + x1) / 2, (y0 + y1) / 2, CEILING_HEIGHT - 0.1]
    light.diffuse = [0.35, 0.35, 0.35]
    light.castshadow = False
    for room in scene.rooms:
        rx0, ry0, rx1, ry1 = room.bounds
        t = 0.05
        _geom(wb, _BOX, ((rx1 - rx0) / 2 + t, (ry1 - ry0) / 2 + t, 0.01), ((rx0 + rx1) / 2, (ry0 + ry1) / 2, -0.01), rgba_=FLOOR_RGBA[room.type])
    wall_mat = mats.get("white", "plastic")
    for w in scene.walls:
        bx0, by0, bx1, by1 = w.bounds
        _geom(wb, _BOX, ((bx1 - bx0) / 2, (by1 - by0) / 2, w.height / 2), ((bx0 + bx1) / 2, (by0 + by1) / 2, w.height / 2),
              material=wall_mat, contype=1, conaffinity=0)
    _geom(wb, _BOX, ((x1 - x0) / 2 + 0.5, (y1 - y0) / 2 + 0.5, 0.02), ((x0 + x1) / 2, (y0 + y1) / 2, CEILING_HEIGHT + 0.02),
          rgba_=(0.95, 0.95, 0.93, 1), group=G_CEILING)
    for o in scene.objects:
        if o.kind == "small" or o.graspable:
            _add_small_object(wb, o, mats)
        else:
            _add_static_object(wb, o, mats)
    _add_robot(spec, robot, mats)
    return spec


def build_model(scene: Scene, robot: RobotSpec, *, timestep: float = 0.005, offscreen: int = 640) -> tuple[mujoco.MjModel, WorldIndex]:
    spec = build_spec(scene, robot, timestep=timestep, offscreen=offscreen)
    try:
        model = spec.compile()
    except Exception as e:  # MuJoCo's compiler message names the element
        raise ValueError(f"scene {scene.scene_id} with robot {robot.name} does not compile: {e}") from e
    return model, index_model(model, scene, robot)


def index_model(model: mujoco.MjModel, scene: Scene, robot: RobotSpec) -> WorldIndex:
    def jq(name):
        return int(model.jnt_qposadr[model.joint(name).id])

    def jd(name):
        return int(model.jnt_dofadr[model.joint(name).id])

    arm_act, arm_qpos, hand_site = {}, {}, {}
    if robot.arm is not None:
        for side in ("r", "l"):
            arm_act[side] = tuple(model.actuator(f"act_{side}_{j}").id for j in ARM_JOINTS)
            arm_qpos[side] = tuple(jq(f"{side}_{j}") for j in ARM_JOINTS)
            hand_site[side] = model.site(f"hand_{side}").id
    base_id = model.body("robot_base").id
    robot_bodies = frozenset(i for i in range(model.nbody) if _is_descendant(model, i, base_id))
    mocap, mocap_body = {}, {}
    for o in scene.objects:
        if o.kind == "small" or o.graspable:
            b = model.body(f"obj:{o.object_id}").id
            mocap[o.object_id] = int(model.body_mocapid[b])
            mocap_body[o.object_id] = b
    return WorldIndex(
        qpos_x=jq("base_x"), qpos_y=jq("base_y"), qpos_yaw=jq("base_yaw"), qpos_z=jq("base_z"),
        dof_base=(jd("base_x"), jd("base_y"), jd("base_yaw"), jd("base_z")),
        act_x=model.actuator("act_x").id, act_y=model.actuator("act_y").id, act_yaw=model.actuator("act_yaw").id, act_z=model.actuator("act_z").id,
        arm_act=arm_act, arm_qpos=arm_qpos, hand_site=hand_site, carry_site=model.site("carry").id,
        ego_cam=model.camera("ego").id, chase_cam=model.camera("chase").id, robot_body_ids=robot_bodies,
        robot_geom=model.geom("robot_collision").id, trunk_body=model.body("robot_trunk").id, mocap=mocap, mocap_body=mocap_body,
    )


def _is_descendant(model: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(model.body_parentid[body])
    return False
