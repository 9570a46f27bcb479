"""Simulator expert trajectories for ``mobilevla data generate --preset smoke|quick``.

Episodes come from the benchmark suites (``mobilevla.tasks``, train split only) and are rolled
out by the simulator's expert (``mobilevla.sim.expert.record_expert_trajectory``) into
``OUT/trajectories/<suite>-<episode>/``. A folder whose ``trajectory.json`` exists is reused,
so an interrupted recording resumes where it stopped.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from .config import DATA_PRESETS


class SimulatorUnavailable(RuntimeError):
    """The simulator or the suites' episode generators are not importable (not built yet)."""


def _need(module: str, attr: str):
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise SimulatorUnavailable(f"--preset needs {module} ({e}); annotate existing folders with --trajectories instead") from None
    fn = getattr(mod, attr, None)
    if fn is None:
        raise SimulatorUnavailable(f"--preset needs {module}.{attr}, which does not exist yet; use --trajectories instead")
    return fn


def _episodes(suite: str, n: int, seed: int) -> list:
    """``n`` train-split episodes of one suite, as the simulator's ``EpisodeSpec``."""
    if suite in ("r2r", "rxr"):
        gen = _need("mobilevla.tasks.vln_suite", "generate_vln_suite")
        episodes, _gt = gen(suite, "train", n)
        to_spec = getattr(importlib.import_module("mobilevla.tasks.vln_suite"), "to_episode_spec", None)
        return [to_spec(e) if to_spec else e for e in episodes]
    if suite == "quard":
        one = _need("mobilevla.tasks.quard", "quard_episode")
        tasks = _need("mobilevla.tasks.quard_rules", "QUARD_TASKS")
        return [one(tasks[k % len(tasks)], "train", k) for k in range(n)]
    raise ValueError(f"unknown suite {suite!r} (expected r2r, rxr or quard)")


def record_preset(preset: str, out_dir: str | Path, *, episodes: int | None = None, seed: int = 0, progress: bool = True) -> list[Path]:
    """Record (or reuse) the preset's expert trajectories; returns their folders."""
    if preset not in DATA_PRESETS:
        raise ValueError(f"unknown data preset {preset!r}; expected one of {sorted(DATA_PRESETS)}")
    p = DATA_PRESETS[preset]
    n = episodes or p["episodes"]
    env_cls = _need("mobilevla.sim.env", "MobileVLAEnv")
    sim_config = _need("mobilevla.sim.config", "SimConfig")
    record = _need("mobilevla.sim.expert", "record_expert_trajectory")
    out = Path(out_dir)
    folders: list[Path] = []
    from tqdm import tqdm

    todo = [(suite, ep) for suite in p["suites"] for ep in _episodes(suite, n, seed)]
    env = None
    try:
        for suite, ep in tqdm(todo, desc="expert rollouts", disable=not progress):
            if getattr(ep, "split", "train") != "train":
                raise ValueError(f"suite {suite} returned a {ep.split!r} episode for the train split")
            folder = out / f"{suite}-{ep.episode_id}".replace("/", "_")
            if not (folder / "trajectory.json").exists():
                if env is None:
                    env = env_cls(sim_config(image_size=p["image_size"], max_steps=p["max_steps"]))
                record(env, ep, folder)
            folders.append(folder)
    finally:
        if env is not None and hasattr(env, "close"):
            env.close()
    return folders
