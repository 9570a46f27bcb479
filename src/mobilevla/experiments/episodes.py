"""An experiment's episodes: the tiny VLN suite of its shape, and the expert's recordings of
the training episodes of every task family (``data.simsource``: with DART noise, extra stop
views and decoys on navigation as the experiment says)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from .presets import ExperimentConfig


def vln_options(p: ExperimentConfig):
    """``tasks.vln_suite.VLNSuiteOptions`` of the experiment's rooms and goal distances."""
    from ..tasks.vln_suite import VLNSuiteOptions

    return VLNSuiteOptions(episodes_per_scene=2, min_rooms=p.min_rooms, max_rooms=p.max_rooms,
                           min_geodesic_m=p.min_geodesic_m, max_geodesic_m=p.max_geodesic_m)


def tiny_vln_episodes(suite: str, split: str, n: int, p: ExperimentConfig, offset: int = 0) -> list:
    """The experiment's VLN suite (``tasks.vln_suite.TINY`` for every preset here): ``EvalEpisode``
    objects with ids ``<suite>-<k+1>``, episodes ``offset .. offset+n-1`` of the split; episode
    ``k`` is the same whatever ``n`` and ``offset`` are."""
    from ..tasks.suites import generated_vln_episodes

    return generated_vln_episodes(suite, split, n, vln_options(p), max_steps=p.vln_max_steps, offset=offset,
                                  id_prefix=f"{suite}-")


def instruction_parts(p: ExperimentConfig) -> dict[str, list]:
    """Per training episode id of the experiment's VLN suites, its instruction's sentences with
    the metres of route left once each is carried out (``tasks.instructions.Instruction.parts``),
    for the data engine (``DataConfig.instruction_parts``)."""
    from ..tasks.vln_suite import generate_vln_suite

    out: dict[str, list] = {}
    for suite, n in p.vln_train.items():
        eps, _ = generate_vln_suite(suite, "train", n, vln_options(p))
        out.update({f"{suite}-{e.episode_id}": e.info["instruction_parts"] for e in eps})
    return out


def train_episodes(p: ExperimentConfig) -> list[tuple[str, Any]]:
    """``(suite, EvalEpisode)`` of the experiment's training episodes: its VLN suites
    (``vln_train``), ``quard_train_per_task`` episodes of each QUARD task and
    ``g1_train_per_task`` trials of each G1 scenario and task."""
    out: list[tuple[str, Any]] = []
    for suite, n in p.vln_train.items():
        out += [(suite, ep) for ep in tiny_vln_episodes(suite, "train", n, p)]
    for suite, n in (("quard", p.quard_train_per_task), ("g1", p.g1_train_per_task)):
        if n:
            from ..tasks.suites import build_episodes

            out += [(suite, ep) for ep in build_episodes(suite, "train", n)]
    return out


def expert_options(p: ExperimentConfig):
    """The experiment's ``data.simsource.ExpertOptions``."""
    from ..data.simsource import ExpertOptions

    return ExpertOptions(perturb=p.expert_perturb, visible_stop_m=p.expert_visible_stop_m, face_turn_frac=p.expert_face_turn_frac,
                         stop_views=p.expert_stop_views, decoy_views=p.expert_decoy_views,
                         g1_reach_perturb=p.expert_g1_reach_perturb)


def trajectory_folder_name(suite: str, ep) -> str:
    """The demo's trajectory folder of a training episode: ``<suite>-<episode id>``."""
    return f"{suite}-{ep.spec.episode_id}".replace("/", "_")


def record_trajectories(p: ExperimentConfig, folder: Path, progress: bool, executor: Any = None,
                        workers: int | None = None) -> dict[str, Any]:
    """The expert's demonstrations of the training episodes (``data.simsource.record_episode``),
    one trajectory folder each under ``folder`` (a folder already recorded is kept); returns the
    folders, their success count and steps, and per task family the episodes and successes.
    ``executor`` (``mobilevla.executor``, default local) and ``workers`` (default the
    experiment's ``stage_workers("sim")``) spread the recordings, a few episodes per task; an episode's
    recording does not depend on which process makes it."""
    from ..data.simsource import close_process_pools
    from ..executor import as_executor, iter_chunks, map_unordered
    from ..trajectory import Trajectory

    items = train_episodes(p)
    names = [trajectory_folder_name(suite, ep) for suite, ep in items]
    todo = [(suite, ep, name) for (suite, ep), name in zip(items, names) if not (folder / name / "trajectory.json").exists()]
    workers = p.stage_workers("sim") if workers is None else int(workers)
    ex = as_executor(executor)
    per_task = 4
    in_process = ex.kind == "local" and (workers <= 1 or len(todo) <= per_task)  # one task: no process to spawn
    chunks = iter_chunks(todo, 1 if in_process else per_task)
    done = 0
    try:
        for recorded in map_unordered(_record_chunk, chunks, workers=workers, executor=ex,
                                      extra=(str(folder.resolve()), int(p.image_size), expert_options(p))):
            done += len(recorded)
            if progress and (done % 10 < len(recorded) or done == len(todo)):
                print(f"  expert rollouts {done}/{len(todo)} to record ({len(items)} in all)", file=sys.stderr, flush=True)
    finally:
        if in_process:
            close_process_pools()
    ok, steps, folders = 0, 0, []
    families: dict[str, dict[str, int]] = {}
    for (suite, _ep), name in zip(items, names):
        d = folder / name
        t = Trajectory.load(d)
        ok += bool(t.success)
        steps += len(t.steps)
        folders.append(str(d))
        fam = families.setdefault(suite, {"episodes": 0, "expert_success": 0})
        fam["episodes"] += 1
        fam["expert_success"] += bool(t.success)
    res: dict[str, Any] = {"trajectories": folders, "expert_success": ok, "steps": steps}
    if set(families) - set(p.vln_train):
        res["families"] = families
    return res


def _record_chunk(chunk: list[tuple[str, Any, str]], out_dir: str, image_size: int, options) -> list[str]:
    """One task: record the demonstrations of ``chunk`` (suite, episode, folder name) under
    ``out_dir`` with this process's simulators; returns the folder names."""
    from ..data.simsource import process_pool, record_episode

    pool = process_pool(image_size)
    for suite, ep, name in chunk:
        record_episode(pool, suite, ep, Path(out_dir) / name, options)
    return [name for _, _, name in chunk]


__all__ = ["vln_options", "tiny_vln_episodes", "instruction_parts", "record_trajectories", "trajectory_folder_name", "train_episodes", "expert_options"]
