"""Simulator expert trajectories for ``mobilevla data generate --preset smoke|quick``.

Episodes come from the benchmark suites of ``mobilevla.tasks`` on the **train split only**:
R2R-CE / RxR-CE-style navigation (``tasks.suites.build_episodes``, whose instructions are
written by the suites' generator ``tasks.instructions.generate_instruction`` from the reference
path and the scene's semantic map) and QUARD tasks (``tasks.quard.quard_episode``, QUARD's
phrasing). Each ``EpisodeSpec`` is rolled out by the simulator's expert
(``mobilevla.sim.expert.record_expert_trajectory``) into ``OUT/trajectories/<suite>-<episode>/``
(``mobilevla.trajectory`` folder format plus ``semantic_map.json``).

Resumable: a folder whose ``trajectory.json`` exists is reused (the file is written last, so a
folder interrupted mid-recording is simply recorded again). Which trajectories are annotated is
a pure function of the preset: episodes whose expert run did not succeed are kept on disk but
left out of the dataset (the engine learns from successful demonstrations only).

QUARD tasks the simulator's expert can demonstrate are used: go-to, go-avoid, go-through,
crawl and distinguish. Go-to / go-avoid / distinguish put the goal at the centre of a solid
target object, which the shortest-path expert can never reach within its stop distance, so the
goal becomes the free approach point in front of the target (``params["approach_xy"]``).
Unload is left out: the expert only walks to the tray (it has no unload sequencing).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import sys
from pathlib import Path
from typing import Any

from .config import DATA_PRESETS

# QUARD tasks the simulator's expert demonstrates correctly, in the order presets cycle them.
QUARD_EXPERT_TASKS = ("crawl", "go_to", "go_through", "go_avoid", "distinguish")
APPROACH_MARGIN_M = 0.45  # approach point: this far from the target's surface (Go2 half length 0.35 m + clearance)


class SimulatorUnavailable(RuntimeError):
    """The simulator or the suites' episode generators are not importable."""


def _need(module: str, attr: str):
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise SimulatorUnavailable(f"--preset needs {module} ({e}); annotate existing folders with --trajectories instead") from None
    fn = getattr(mod, attr, None)
    if fn is None:
        raise SimulatorUnavailable(f"--preset needs {module}.{attr}, which does not exist; use --trajectories instead")
    return fn


def _approach_goal(spec) -> Any:
    """Move a QUARD goal that sits inside a solid target object to the free point in front of it."""
    task = spec.task.removeprefix("quard_")
    if task not in ("go_to", "go_avoid", "distinguish"):
        return spec
    tx, ty = spec.goal_xy
    target = next((o for o in spec.scene_options.get("extra_objects", [])
                   if math.dist(o["position"][:2], (tx, ty)) < 1e-6 and o.get("collides", True)), None)
    if target is None:
        return spec
    dx, dy = tx - spec.start.x, ty - spec.start.y
    n = math.hypot(dx, dy)
    if n < 1e-6:
        return spec
    back = 0.5 * max(target["size"][:2]) + APPROACH_MARGIN_M
    ax, ay = tx - dx / n * back, ty - dy / n * back
    params = dict(spec.params, approach_xy=[round(ax, 4), round(ay, 4)])
    return dataclasses.replace(spec, goal_xy=(ax, ay), params=params)


def preset_episodes(preset: str, episodes: int | None = None, max_steps: int | None = None) -> list[tuple[str, Any]]:
    """``(suite, EpisodeSpec)`` pairs of a preset, train split, deterministic.

    ``episodes`` overrides every suite's count (QUARD: episodes in all, cycling the tasks).
    """
    if preset not in DATA_PRESETS:
        raise ValueError(f"unknown data preset {preset!r}; expected one of {sorted(DATA_PRESETS)}")
    p = DATA_PRESETS[preset]
    cap = max_steps or p["max_steps"]
    out: list[tuple[str, Any]] = []
    for suite, n in p["suites"].items():
        n = int(episodes or n)
        if n <= 0:
            continue
        if suite in ("r2r", "rxr"):
            build = _need("mobilevla.tasks.suites", "build_episodes")
            specs = [e.spec for e in build(suite, "train", n)]
        elif suite == "quard":
            one = _need("mobilevla.tasks.quard", "quard_episode")
            specs = [_approach_goal(one(QUARD_EXPERT_TASKS[k % len(QUARD_EXPERT_TASKS)], "train", k // len(QUARD_EXPERT_TASKS)))
                     for k in range(n)]
        else:
            raise ValueError(f"unknown suite {suite!r} in preset {preset!r} (expected r2r, rxr or quard)")
        for s in specs:
            if s.split != "train":
                raise ValueError(f"suite {suite} returned a {s.split!r} episode ({s.episode_id}) for the train split")
            out.append((suite, dataclasses.replace(s, max_steps=min(int(s.max_steps), cap))))
    return out


def _folder_name(suite: str, episode_id: str) -> str:
    eid = episode_id if episode_id.startswith(f"{suite}-") else f"{suite}-{episode_id}"
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in eid)


def record_preset(preset: str, out_dir: str | Path, *, episodes: int | None = None, seed: int = 0, progress: bool = True,
                  include_failed: bool = False, executor: Any = None, workers: int = 1, chunk: int = 4) -> list[Path]:
    """Record (or reuse) the preset's expert trajectories; returns the folders to annotate.

    ``seed`` is not used: the suites' episodes are deterministic from (suite, split, index).
    ``executor`` (``mobilevla.executor``: ``"local"``, the default, or ``"ray"``) and
    ``workers`` spread the recordings, ``chunk`` episodes per task; each task writes its
    folders (on a cluster, ``out_dir`` must be a filesystem every node sees).
    """
    from ..executor import as_executor, iter_chunks, map_unordered

    p = DATA_PRESETS.get(preset)
    todo = preset_episodes(preset, episodes)
    _need("mobilevla.sim.expert", "record_expert_trajectory")
    out = Path(out_dir).resolve()
    ok: dict[str, bool] = {}
    to_record = []
    for suite, ep in todo:
        tj = out / _folder_name(suite, ep.episode_id) / "trajectory.json"
        if tj.exists():
            ok[tj.parent.name] = bool(json.loads(tj.read_text(encoding="utf-8")).get("success"))
        else:
            to_record.append((suite, ep))
    from tqdm import tqdm

    ex = as_executor(executor)
    in_process = ex.kind == "local" and workers <= 1
    size = 1 if in_process else max(1, chunk)
    bar = tqdm(total=len(to_record), desc="expert rollouts", disable=not progress, dynamic_ncols=True)
    try:
        for res in map_unordered(_record_chunk, iter_chunks(to_record, size), workers=workers, executor=ex,
                                 extra=(str(out), int(p["image_size"]), int(p["max_steps"]))):
            for name, success in res:
                ok[name] = success
            bar.update(len(res))
    finally:
        bar.close()
        if in_process:
            _close_env()
    folders: list[Path] = []
    failed: list[str] = []
    for suite, ep in todo:
        name = _folder_name(suite, ep.episode_id)
        if ok[name] or include_failed:
            folders.append(Path(out_dir) / name)
        else:
            failed.append(name)
    if failed:
        print(f"expert rollouts: {len(failed)} of {len(todo)} did not succeed and are not annotated: {', '.join(failed)}", file=sys.stderr)
    if not folders:
        raise RuntimeError(f"preset {preset}: no successful expert trajectory out of {len(todo)}")
    return folders


_ENV: dict[tuple[int, int], Any] = {}  # this process's simulator, reused across tasks


def _record_chunk(items: list[tuple[str, Any]], out_dir: str, image_size: int, max_steps: int) -> list[tuple[str, bool]]:
    """One task: record the expert trajectories of ``items``; returns ``(folder name, success)``."""
    record = _need("mobilevla.sim.expert", "record_expert_trajectory")
    env = _ENV.get((image_size, max_steps))
    if env is None:
        env_cls = _need("mobilevla.sim.env", "MobileVLAEnv")
        sim_config = _need("mobilevla.sim.config", "SimConfig")
        _close_env()
        env = _ENV[(image_size, max_steps)] = env_cls(sim_config(robot="go2", image_size=image_size, max_steps=max_steps))
    res = []
    for suite, ep in items:
        name = _folder_name(suite, ep.episode_id)
        res.append((name, bool(record(env, ep, Path(out_dir) / name, suite=suite).success)))
    return res


def _close_env() -> None:
    envs = list(_ENV.values())
    _ENV.clear()
    for env in envs:
        if hasattr(env, "close"):
            env.close()


__all__ = ["record_preset", "preset_episodes", "SimulatorUnavailable", "QUARD_EXPERT_TASKS"]
