"""The MuJoCo simulator: procedural apartments, Go2 / G1 embodiments, RGB-D + point clouds,
navigation grid, embodiment-side skills, a labelling expert and a gymnasium Env.

Heavy modules (mujoco, scipy) load lazily: ``from mobilevla.sim import MobileVLAEnv`` imports
them, ``import mobilevla.sim`` does not. ``MUJOCO_GL`` defaults to ``egl`` (``osmesa`` when
there is no EGL library) here, before anything imports mujoco.
"""

from __future__ import annotations

import importlib
import os

if "MUJOCO_GL" not in os.environ:
    import ctypes.util

    # headless: EGL when its library is present, else OSMesa (software)
    os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "osmesa"

_EXPORTS = {
    "SimConfig": "config",
    "generate_scene": "scenes", "scene_seeds": "scenes", "Scene": "scenes", "SceneObject": "scenes", "SceneOptions": "scenes",
    "RobotSpec": "robots", "GO2": "robots", "G1": "robots", "get_robot": "robots",
    "NavGrid": "navgrid",
    "depth_to_points": "sensors",
    "EpisodeSpec": "episode", "sample_episodes": "episode",
    "MobileVLAEnv": "env",
    "ExpertPolicy": "expert", "record_expert_trajectory": "expert", "Perturbation": "expert", "StopViews": "expert",
    "render_topdown": "render", "write_video": "render",
}


def __getattr__(name: str):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'mobilevla.sim' has no attribute {name!r}")
    return getattr(importlib.import_module(f".{mod}", __name__), name)


__all__ = sorted(_EXPORTS)
