"""Optional Habitat backend: run real R2R-CE / RxR-CE episodes (Matterport3D scenes) where
``habitat-sim`` and ``habitat-lab`` are installed (``pip install mobilevla[habitat]`` plus the
MP3D scene data). Nothing here is imported unless it is used; habitat-sim cannot be installed
on the CPU development machine, so this module is not exercised by the test suite beyond its
clear failure when Habitat is missing.

``HabitatVLNEnv`` mirrors the parts of ``MobileVLAEnv`` the evaluation runner uses:
``reset(options={"episode": VLNEpisode}) -> (obs, info)`` and ``step(TaskAction | int)``, with
``info`` keys ``position`` (sim frame, z up), ``geodesic_distance_m``, ``stopped`` and ``step``.
The runner uses it for VLN-CE episodes whose scene is not a ``mobilevla/...`` scene (the MP3D
folder comes from ``MOBILEVLA_HABITAT_SCENES``); ``random`` and ``forward`` run there, the
oracle needs the MuJoCo scenes' navigation grid. A
``TaskAction`` is mapped to VLN-CE's discrete actions (STOP / MOVE_FORWARD 0.25 m / TURN 15 deg)
by ``to_discrete``.
"""

from __future__ import annotations

import math
from typing import Any

from ..types import TaskAction
from .vln import VLNEpisode, r2r_to_sim, sim_to_r2r, yaw_to_r2r_rotation

HABITAT_MISSING = (
    "the Habitat backend needs habitat-sim and habitat-lab (pip install 'mobilevla[habitat]' and the "
    "Matterport3D scenes); they are not installed here. Generated suites run in the MuJoCo simulator instead."
)


def habitat_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("habitat_sim") is not None


def to_discrete(action: TaskAction | int, period_s: float = 0.25) -> int:
    """VLN-CE action id of a command: STOP 0, MOVE_FORWARD 1, TURN_LEFT 2, TURN_RIGHT 3."""
    if isinstance(action, int):
        return action
    if action.behavior == "stop":
        return 0
    turn_units = abs(action.omega) * period_s / math.radians(15.0)  # how many 15-degree turns
    fwd_units = max(action.vx, 0.0) * period_s / 0.25  # how many 0.25 m steps
    if turn_units >= 0.5 and turn_units >= fwd_units:
        return 2 if action.omega > 0 else 3
    return 1


class HabitatVLNEnv:
    """A thin VLN-CE environment over habitat-sim (discrete actions, sliding on)."""

    def __init__(self, scenes_dir: str, forward_m: float = 0.25, turn_deg: float = 15.0, max_steps: int = 500):
        if not habitat_available():
            raise RuntimeError(HABITAT_MISSING)
        import habitat_sim  # noqa: F401  (imported lazily: heavy, optional)

        self._hs = habitat_sim
        self.scenes_dir = scenes_dir
        self.forward_m, self.turn_deg, self.max_steps = forward_m, turn_deg, max_steps
        self.sim = None
        self.scene = None

    def _make_sim(self, scene_id: str) -> None:
        hs = self._hs
        if self.sim is not None and self.scene == scene_id:
            return
        if self.sim is not None:
            self.sim.close()
        backend = hs.SimulatorConfiguration()
        backend.scene_id = f"{self.scenes_dir.rstrip('/')}/{scene_id}"
        backend.allow_sliding = True
        agent = hs.agent.AgentConfiguration()
        rgb = hs.CameraSensorSpec()
        rgb.uuid, rgb.sensor_type, rgb.resolution = "rgb", hs.SensorType.COLOR, [224, 224]
        depth = hs.CameraSensorSpec()
        depth.uuid, depth.sensor_type, depth.resolution = "depth", hs.SensorType.DEPTH, [224, 224]
        agent.sensor_specifications = [rgb, depth]
        agent.action_space = {
            "move_forward": hs.agent.ActionSpec("move_forward", hs.agent.ActuationSpec(amount=self.forward_m)),
            "turn_left": hs.agent.ActionSpec("turn_left", hs.agent.ActuationSpec(amount=self.turn_deg)),
            "turn_right": hs.agent.ActionSpec("turn_right", hs.agent.ActuationSpec(amount=self.turn_deg)),
        }
        self.sim = hs.Simulator(hs.Configuration(backend, [agent]))
        self.scene = scene_id

    def _geodesic(self, pos_r2r: list[float]) -> float:
        path = self._hs.ShortestPath()
        path.requested_start = pos_r2r
        path.requested_end = self.goal_r2r
        self.sim.pathfinder.find_path(path)
        return float(path.geodesic_distance)

    def _info(self) -> dict[str, Any]:
        st = self.sim.get_agent(0).get_state()
        p = [float(v) for v in st.position]
        return {"episode_id": self.episode_id, "step": self.t, "position": r2r_to_sim(p),
                "geodesic_distance_m": self._geodesic(p), "euclidean_distance_m": math.dist(p, self.goal_r2r),
                "stopped": self.stopped}

    def reset(self, options: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
        ep: VLNEpisode = options["episode"]
        self._make_sim(ep.scene_id)
        self.goal_r2r = sim_to_r2r(ep.goal_xyz)
        st = self._hs.AgentState()
        st.position = sim_to_r2r(ep.start_xyz)
        st.rotation = yaw_to_r2r_rotation(ep.start_yaw)
        self.sim.get_agent(0).set_state(st)
        self.stopped, self.t, self.episode_id = False, 0, ep.episode_id
        return self.sim.get_sensor_observations(), self._info()

    def step(self, action: TaskAction | int):
        k = to_discrete(action)
        self.t += 1
        if k == 0:
            self.stopped = True
            obs = self.sim.get_sensor_observations()
        else:
            obs = self.sim.step({1: "move_forward", 2: "turn_left", 3: "turn_right"}[k])
        info = self._info()
        return obs, 0.0, self.stopped, self.t >= self.max_steps, info

    def close(self) -> None:
        if self.sim is not None:
            self.sim.close()
            self.sim = None
