"""Embodiment specs modelled on the real robots (Unitree Go2 quadruped, Unitree G1 humanoid).

Only numbers live here (sizes, camera mount, velocity limits, skill sets, arm geometry);
``mobilevla.sim.world`` builds the MuJoCo bodies from them.

Locomotion is kinematic-planar, not legged gait physics: the base has slide-x, slide-y and
yaw-hinge joints driven by velocity actuators (force-limited, so it accelerates like a real
base) and a slide-z joint for the body height (stand / sit / crawl). Its collision body is a
capsule (Go2: lying along x, 0.70 x 0.30 m; G1: upright, 0.40 m across), frictionless against
walls and furniture, so the robot is blocked by them and slides along them as in VLN-CE.

Camera: a D435i-like pinhole. The D435i depth FOV is about 87 x 58 degrees (H x V); for the
square images used here we take the centre square crop: 58 degrees vertical and horizontal.
Depth is valid in 0.2 .. 10 m (0 elsewhere).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..types import CameraIntrinsics, VelocityLimits

D435I_VFOV_DEG = 58.0  # square-image approximation of the D435i depth camera (centre crop)
D435I_RANGE_M = (0.2, 10.0)

COMMON_SKILLS = ("locomotion", "stop", "stand", "sit", "unload")


@dataclass(frozen=True)
class ArmSpec:
    """A 3-joint kinematic arm (shoulder yaw, shoulder pitch, elbow) ending in a hand site."""

    shoulder: tuple[float, float, float]  # right shoulder in the trunk frame at standing height; left mirrors y
    upper_m: float = 0.32
    fore_m: float = 0.36  # forearm + hand, to the grasp point
    yaw_range: tuple[float, float] = (-1.2, 1.2)
    pitch_range: tuple[float, float] = (-2.6, 1.6)  # + points the arm down
    elbow_range: tuple[float, float] = (-2.6, 0.2)
    rest: tuple[float, float, float] = (0.0, 1.45, -0.15)  # arm hanging down
    grasp_radius_m: float = 0.08  # an object is graspable when its centre is this close to the hand

    @property
    def reach_m(self) -> float:
        return self.upper_m + self.fore_m


@dataclass(frozen=True)
class RobotSpec:
    name: str
    body_size: tuple[float, float, float]  # length, width, height when standing (m)
    mass_kg: float
    collision: str  # capsule_x (lying along the body) | capsule_z (upright)
    collision_radius: float
    collision_half_length: float  # half the capsule's segment length
    stand_z: float  # collision-centre height when standing
    sit_z: float
    crawl_z: float | None  # None: the robot cannot crawl
    nav_radius: float  # inflation radius of the navigation grid
    camera_pos: tuple[float, float, float]  # in the trunk frame relative to the collision centre (x fwd, y left, z up)
    camera_pitch_deg: float  # downward tilt
    limits: VelocityLimits
    crawl_limits: VelocityLimits | None
    skills: tuple[str, ...]
    arm: ArmSpec | None = None
    carry_pos: tuple[float, float, float] = (0.0, 0.0, 0.25)  # where a carried object rides (trunk frame)
    vfov_deg: float = D435I_VFOV_DEG
    depth_range_m: tuple[float, float] = D435I_RANGE_M
    accel_limit: float = 6.0  # m/s^2 the base actuators can deliver
    yaw_accel_limit: float = 20.0  # rad/s^2
    extra: dict = field(default_factory=dict)

    def intrinsics(self, size: int) -> CameraIntrinsics:
        return CameraIntrinsics.from_fov(size, size, self.vfov_deg)

    @property
    def hfov_deg(self) -> float:
        return self.vfov_deg  # square images

    def collision_z_range(self, z: float) -> tuple[float, float]:
        """Vertical extent of the collision capsule when its centre is at height ``z``."""
        if self.collision == "capsule_x":
            return (z - self.collision_radius, z + self.collision_radius)
        return (z - self.collision_half_length - self.collision_radius, z + self.collision_half_length + self.collision_radius)

    def camera_height(self, z: float | None = None) -> float:
        return (self.stand_z if z is None else z) + self.camera_pos[2]


GO2 = RobotSpec(
    name="go2",
    body_size=(0.70, 0.31, 0.40),
    mass_kg=15.0,
    collision="capsule_x",
    collision_radius=0.15,
    collision_half_length=0.20,  # 0.70 m nose to tail
    stand_z=0.25,  # capsule spans 0.10 .. 0.40 m
    sit_z=0.17,
    crawl_z=0.16,  # spans 0.01 .. 0.31 m: fits under a bar at 0.33 m
    # the grid is inflated by the turn-in-place circle (capsule half length + radius = 0.35 m), so
    # every cell the grid calls free lets the body turn on the spot (doorways of 0.9 m keep a
    # free lane of >= 3 cells at 5 cm); G1's upright capsule (0.20 m) turns inside its 0.25 m
    nav_radius=0.35,
    camera_pos=(0.30, 0.0, 0.05),  # front RGB-D camera ~0.30 m above the floor
    camera_pitch_deg=0.0,
    # Unitree's documented Move ranges are vx -2.5..3.8, vy -1..1, vyaw -4..4; indoors we cap lower.
    limits=VelocityLimits(vx=(-1.0, 1.5), vy=(-0.6, 0.6), omega=(-2.0, 2.0)),
    crawl_limits=VelocityLimits(vx=(-0.3, 0.4), vy=(-0.2, 0.2), omega=(-1.0, 1.0)),
    skills=COMMON_SKILLS + ("crawl",),
    carry_pos=(-0.05, 0.0, 0.22),
)

G1 = RobotSpec(
    name="g1",
    body_size=(0.30, 0.45, 1.32),
    mass_kg=35.0,
    collision="capsule_z",
    collision_radius=0.20,
    collision_half_length=0.45,  # spans 0.05 .. 1.35 m
    stand_z=0.70,
    sit_z=0.45,
    crawl_z=None,
    nav_radius=0.25,
    camera_pos=(0.08, 0.0, 0.55),  # head camera ~1.25 m above the floor
    camera_pitch_deg=30.0,
    limits=VelocityLimits(vx=(-0.6, 1.0), vy=(-0.5, 0.5), omega=(-1.5, 1.5)),
    crawl_limits=None,
    skills=COMMON_SKILLS + ("reach", "grasp", "lift", "transport", "place"),
    arm=ArmSpec(shoulder=(0.02, -0.19, 0.35)),  # shoulder ~1.05 m above the floor
    carry_pos=(0.30, 0.0, 0.30),
)

ROBOTS: dict[str, RobotSpec] = {"go2": GO2, "g1": G1}


def get_robot(name: str) -> RobotSpec:
    try:
        return ROBOTS[name]
    except KeyError:
        raise ValueError(f"unknown robot {name!r}; known: {sorted(ROBOTS)}") from None


def arm_ik(spec: ArmSpec, target: tuple[float, float, float]) -> tuple[float, float, float] | None:
    """Joint angles (yaw, pitch, elbow) putting the hand at ``target`` given in the shoulder
    frame (x fwd, y left, z up); None when out of reach or out of the joint ranges."""
    dx, dy, dz = target
    yaw = math.atan2(dy, dx)
    if not spec.yaw_range[0] <= yaw <= spec.yaw_range[1]:
        return None
    r = math.hypot(dx, dy)
    d2 = r * r + dz * dz
    l1, l2 = spec.upper_m, spec.fore_m
    D = (d2 - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    if D > 1.0 or D < -1.0:
        return None
    phi = math.acos(D)  # bend between the links
    line = math.atan2(dz, r)  # elevation of the shoulder->target line
    e1 = line - math.atan2(l2 * math.sin(phi), l1 + l2 * math.cos(phi))  # elbow below the line
    pitch = -e1  # + pitch points the upper arm down
    elbow = -phi  # hinge about +y: negative raises the forearm relative to the upper arm
    if not (spec.pitch_range[0] <= pitch <= spec.pitch_range[1] and spec.elbow_range[0] <= elbow <= spec.elbow_range[1]):
        return None
    return (yaw, pitch, elbow)


__all__ = ["ArmSpec", "RobotSpec", "GO2", "G1", "ROBOTS", "get_robot", "arm_ik", "D435I_VFOV_DEG", "D435I_RANGE_M"]
