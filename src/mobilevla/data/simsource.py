"""Simulator expert demonstrations of every task, for ``mobilevla data generate --record
smoke|quick`` and the experiments' episodes stage (``experiments.episodes``): one recorder.

Episodes come from the benchmark suites of ``mobilevla.tasks`` on the **train split only**,
one task family per suite:

=======  ======  ==================================================================
family   robot   episodes and demonstrator
=======  ======  ==================================================================
r2r      Go2     R2R-CE-style navigation (``tasks.suites``); the shortest-path expert
rxr      Go2     RxR-CE-style navigation (longer instructions); the same expert
quard    Go2     the six QUARD tasks (``tasks.quard.quard_episode``, cycled in
                 ``QUARD_EXPERT_TASKS`` order); the expert with its QUARD sequencing
                 (distinguish: face the named target; crawl under the bar; unload:
                 ``align_unload`` then ``unload`` over the tray)
g1       G1      Tabletop, Shelf/Cabinet, Cluttered x pick, search_pick, pick_place,
                 long_horizon (``tasks.manipulation.g1_episode``); the suite's plan
                 (navigate, then reach / grasp / lift / place) labelled by the expert
                 (``data.plan_expert``)
=======  ======  ==================================================================

Each episode is rolled out into ``OUT/trajectories/<suite>-<episode>/`` (``mobilevla.trajectory``
folder format plus ``semantic_map.json``) and its success is the task's own rule (VLN: stopped
within the goal radius; QUARD: ``quard_success``; G1: Nav. and Manip., ``tasks.g1_rules``).

Resumable: a folder whose ``trajectory.json`` exists is reused (the file is written last, so a
folder interrupted mid-recording is simply recorded again). Which trajectories are annotated is
a pure function of the preset: episodes whose expert run did not succeed are kept on disk but
left out of the dataset (the engine learns from successful demonstrations only).

Go-to / go-avoid / distinguish put the goal at the centre of a solid target object, which the
shortest-path expert can never reach within its stop distance, so for the data presets the goal
becomes the free approach point in front of the target (``params["approach_xy"]``).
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

# QUARD tasks in the order presets cycle them (all six; crawl first)
QUARD_EXPERT_TASKS = ("crawl", "go_to", "go_through", "go_avoid", "distinguish", "unload")
FAMILIES = ("r2r", "rxr", "quard", "g1")
APPROACH_MARGIN_M = 0.45  # approach point: this far from the target's surface (Go2 half length 0.35 m + clearance)


class SimulatorUnavailable(RuntimeError):
    """The simulator or the suites' episode generators are not importable."""


G1_REACH_PERTURB_MIN_M = 1.5  # beyond the arm's 1.2 m candidate range (sim.skills): the reach fails


@dataclasses.dataclass(frozen=True)
class ExpertOptions:
    """How the expert records: DART noise, extra stop views and decoys apply to navigation
    (r2r, rxr) only; the visible stop and the final turn speed to every Go2 task; the premature
    reaches to the G1 plans."""

    perturb: float = 0.0  # sim.expert.Perturbation.rate (0: off)
    visible_stop_m: float | None = None
    face_turn_frac: float = 1.0
    stop_views: int = 0  # sim.expert.StopViews.n (0: none)
    decoy_views: int = 0  # sim.expert.DecoyViews.n (0: none)
    # G1 trials: chance per walking decision, farther than G1_REACH_PERTURB_MIN_M from the site,
    # of a premature reach held for 1-2 periods (it fails out of reach; the plan walks on)
    g1_reach_perturb: float = 0.0

    def g1_perturbation(self):
        """The G1 plan's ``sim.expert.Perturbation`` (None: off)."""
        from ..sim.expert import Perturbation

        if self.g1_reach_perturb <= 0:
            return None
        return Perturbation(rate=self.g1_reach_perturb, min_steps=1, max_steps=2, behaviors=("reach",),
                            min_goal_m=G1_REACH_PERTURB_MIN_M)

    def expert_kwargs(self, suite: str) -> dict[str, Any]:
        """``record_expert_trajectory``'s keyword arguments for an episode of ``suite``."""
        from ..sim.expert import DecoyViews, Perturbation, StopViews

        vln = suite in ("r2r", "rxr")
        view_m = self.visible_stop_m or 2.0
        return {
            "perturb": Perturbation(rate=self.perturb) if self.perturb > 0 and vln else None,
            "visible_stop_m": self.visible_stop_m, "face_turn_frac": self.face_turn_frac,
            "stop_views": StopViews(n=self.stop_views, max_m=view_m) if self.stop_views > 0 and vln else None,
            "decoy_views": DecoyViews(n=self.decoy_views, max_m=view_m) if self.decoy_views > 0 and vln else None,
        }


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


def family_episodes(suite: str, n: int, split: str = "train") -> list[Any]:
    """``n`` deterministic ``EvalEpisode`` objects of one task family: VLN episodes, QUARD
    episodes cycling ``QUARD_EXPERT_TASKS``, G1 trials cycling scenario x task."""
    if suite in ("r2r", "rxr"):
        return list(_need("mobilevla.tasks.suites", "build_episodes")(suite, split, n))
    EvalEpisode = _need("mobilevla.tasks.suites", "EvalEpisode")
    if suite == "quard":
        one, plan = _need("mobilevla.tasks.quard", "quard_episode"), _need("mobilevla.tasks.quard", "quard_plan")
        out = []
        for k in range(n):
            task = QUARD_EXPERT_TASKS[k % len(QUARD_EXPERT_TASKS)]
            s = one(task, split, k // len(QUARD_EXPERT_TASKS))
            out.append(EvalEpisode(s.episode_id, "quard", split, s, s.max_steps, "go2", meta={"task": task}, plan=plan(s)))
        return out
    if suite == "g1":
        tasks = _need("mobilevla.tasks.manipulation", "G1_TASKS")
        one = _need("mobilevla.tasks.manipulation", "g1_episode")
        pairs = [(sc, t) for sc, ts in tasks.items() for t in ts]
        out = []
        for k in range(n):
            sc, t = pairs[k % len(pairs)]
            s, plan, goal = one(sc, t, split, k // len(pairs))
            out.append(EvalEpisode(s.episode_id, "g1", split, s, s.max_steps, "g1", meta={"scenario": sc, "task": t, "goal": goal}, plan=plan))
        return out
    raise ValueError(f"unknown task family {suite!r} (expected one of {list(FAMILIES)})")


def preset_items(preset: str, episodes: int | None = None, max_steps: int | None = None) -> list[tuple[str, Any]]:
    """``(suite, EvalEpisode)`` pairs of a data preset, train split, deterministic, the step cap applied.

    ``episodes`` overrides every suite's count (QUARD and G1: episodes in all, cycling the tasks).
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
        if suite not in FAMILIES:
            raise ValueError(f"unknown suite {suite!r} in preset {preset!r} (expected one of {list(FAMILIES)})")
        for e in family_episodes(suite, n):
            if e.spec.split != "train":
                raise ValueError(f"suite {suite} returned a {e.spec.split!r} episode ({e.episode_id}) for the train split")
            spec = _approach_goal(e.spec) if suite == "quard" else e.spec
            steps = min(int(spec.max_steps), cap)
            out.append((suite, dataclasses.replace(e, spec=dataclasses.replace(spec, max_steps=steps), max_steps=steps)))
    return out


def preset_episodes(preset: str, episodes: int | None = None, max_steps: int | None = None) -> list[tuple[str, Any]]:
    """``(suite, EpisodeSpec)`` pairs of a preset (``preset_items``' specs)."""
    return [(s, e.spec) for s, e in preset_items(preset, episodes, max_steps)]


def folder_name(suite: str, episode_id: str) -> str:
    """A trajectory folder's name: ``<suite>-<episode id>`` (the suite once), filesystem-safe."""
    eid = episode_id if episode_id.startswith(f"{suite}-") else f"{suite}-{episode_id}"
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in eid)


class EnvPool:
    """One simulator per (robot, image size, step cap), reused across episodes."""

    def __init__(self, image_size: int, max_steps: int | None = None):
        self.image_size, self.max_steps = int(image_size), max_steps
        self._envs: dict[str, Any] = {}

    def get(self, robot: str):
        env = self._envs.get(robot)
        if env is None:
            env_cls = _need("mobilevla.sim.env", "MobileVLAEnv")
            sim_config = _need("mobilevla.sim.config", "SimConfig")
            kw = {"max_steps": int(self.max_steps)} if self.max_steps else {}
            env = self._envs[robot] = env_cls(sim_config(robot=robot, image_size=self.image_size, render=True, **kw))
        return env

    def close(self) -> None:
        envs = list(self._envs.values())
        self._envs.clear()
        for env in envs:
            if hasattr(env, "close"):
                env.close()


def record_episode(pool: EnvPool, suite: str, episode, folder: Path, options: ExpertOptions | None = None):
    """Record one demonstration into ``folder`` and return its ``Trajectory``: G1 episodes by
    their plan (``data.plan_expert``), every other task by the simulator expert."""
    env = pool.get(episode.spec.robot)
    if suite == "g1":
        return _need("mobilevla.data.plan_expert", "record_plan_trajectory")(env, episode, folder, suite=suite,
                                                                              perturb=(options or ExpertOptions()).g1_perturbation())
    record = _need("mobilevla.sim.expert", "record_expert_trajectory")
    return record(env, episode.spec, folder, suite=suite, **(options or ExpertOptions()).expert_kwargs(suite))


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
    todo = preset_items(preset, episodes)
    _need("mobilevla.sim.expert", "record_expert_trajectory")
    out = Path(out_dir).resolve()
    ok: dict[str, bool] = {}
    to_record = []
    for suite, ep in todo:
        tj = out / folder_name(suite, ep.episode_id) / "trajectory.json"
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
            close_process_pools()
    folders: list[Path] = []
    failed: list[str] = []
    for suite, ep in todo:
        name = folder_name(suite, ep.episode_id)
        if ok[name] or include_failed:
            folders.append(Path(out_dir) / name)
        else:
            failed.append(name)
    if failed:
        print(f"expert rollouts: {len(failed)} of {len(todo)} did not succeed and are not annotated: {', '.join(failed)}", file=sys.stderr)
    if not folders:
        raise RuntimeError(f"preset {preset}: no successful expert trajectory out of {len(todo)}")
    return folders


_POOLS: dict[tuple[int, int | None], EnvPool] = {}  # this process's simulators, reused across tasks


def process_pool(image_size: int, max_steps: int | None = None) -> EnvPool:
    """This process's ``EnvPool`` for (image size, step cap), made once and reused by every
    recording task the process runs (another size closes the one before);
    ``close_process_pools`` ends them."""
    pool = _POOLS.get((image_size, max_steps))
    if pool is None:
        close_process_pools()
        pool = _POOLS[(image_size, max_steps)] = EnvPool(image_size, max_steps)
    return pool


def _record_chunk(items: list[tuple[str, Any]], out_dir: str, image_size: int, max_steps: int) -> list[tuple[str, bool]]:
    """One task: record the demonstrations of ``items``; returns ``(folder name, success)``."""
    pool = process_pool(image_size, max_steps)
    res = []
    for suite, ep in items:
        name = folder_name(suite, ep.episode_id)
        res.append((name, bool(record_episode(pool, suite, ep, Path(out_dir) / name).success)))
    return res


def close_process_pools() -> None:
    pools = list(_POOLS.values())
    _POOLS.clear()
    for pool in pools:
        pool.close()


__all__ = ["record_preset", "record_episode", "process_pool", "close_process_pools", "preset_episodes", "preset_items", "family_episodes", "folder_name", "EnvPool",
           "ExpertOptions", "SimulatorUnavailable", "QUARD_EXPERT_TASKS", "FAMILIES"]
