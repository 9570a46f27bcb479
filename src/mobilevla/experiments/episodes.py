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
                         stop_views=p.expert_stop_views, decoy_views=p.expert_decoy_views)


def record_trajectories(p: ExperimentConfig, folder: Path, progress: bool) -> dict[str, Any]:
    """The expert's demonstrations of the training episodes (``data.simsource.record_episode``),
    one trajectory folder each under ``folder`` (a folder already recorded is kept); returns the
    folders, their success count and steps, and per task family the episodes and successes."""
    from ..data.simsource import EnvPool, record_episode
    from ..trajectory import Trajectory

    items = train_episodes(p)
    opts = expert_options(p)
    pool = EnvPool(p.image_size)
    ok, steps, folders = 0, 0, []
    families: dict[str, dict[str, int]] = {}
    try:
        for k, (suite, ep) in enumerate(items, 1):
            d = folder / f"{suite}-{ep.spec.episode_id}".replace("/", "_")
            if not (d / "trajectory.json").exists():
                record_episode(pool, suite, ep, d, opts)
            t = Trajectory.load(d)
            ok += bool(t.success)
            steps += len(t.steps)
            folders.append(str(d))
            fam = families.setdefault(suite, {"episodes": 0, "expert_success": 0})
            fam["episodes"] += 1
            fam["expert_success"] += bool(t.success)
            if progress and (k % 10 == 0 or k == len(items)):
                print(f"  expert rollouts {k}/{len(items)}", file=sys.stderr, flush=True)
    finally:
        pool.close()
    res: dict[str, Any] = {"trajectories": folders, "expert_success": ok, "steps": steps}
    if set(families) - set(p.vln_train):
        res["families"] = families
    return res


__all__ = ["vln_options", "tiny_vln_episodes", "record_trajectories", "train_episodes", "expert_options"]
