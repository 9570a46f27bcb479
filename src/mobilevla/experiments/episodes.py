"""An experiment's episodes: the tiny VLN suite of its shape, and the expert's recordings of
the training episodes (with DART noise, extra stop views and decoys as the experiment says)."""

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


def record_trajectories(p: ExperimentConfig, folder: Path, progress: bool) -> dict[str, Any]:
    """The expert's rollouts of the training episodes, one trajectory folder each under
    ``folder`` (a folder already recorded is kept); returns the folders and their success count."""
    from ..sim.expert import DecoyViews, Perturbation, StopViews, record_expert_trajectory
    from ..tasks.suites import make_env
    from ..trajectory import Trajectory

    specs: list[tuple[str, Any]] = []
    for suite, n in p.vln_train.items():
        for ep in tiny_vln_episodes(suite, "train", n, p):
            specs.append((suite, ep.spec))
    if p.quard_train_per_task:
        from ..tasks.quard import quard_episode
        from ..tasks.quard_rules import QUARD_TASKS

        for task in QUARD_TASKS:
            for i in range(p.quard_train_per_task):
                specs.append(("quard", quard_episode(task, "train", i)))
    env = None
    ok, steps, folders = 0, 0, []
    try:
        for k, (suite, spec) in enumerate(specs, 1):
            d = folder / f"{suite}-{spec.episode_id}".replace("/", "_")
            if not (d / "trajectory.json").exists():
                env = env or make_env("go2", p.image_size, render=True)
                vln = suite != "quard"
                perturb = Perturbation(rate=p.expert_perturb) if p.expert_perturb > 0 and vln else None
                views = (StopViews(n=p.expert_stop_views, max_m=p.expert_visible_stop_m or 2.0)
                         if p.expert_stop_views > 0 and vln else None)
                decoys = (DecoyViews(n=p.expert_decoy_views, max_m=p.expert_visible_stop_m or 2.0)
                          if p.expert_decoy_views > 0 and vln else None)
                record_expert_trajectory(env, spec, d, suite=suite, perturb=perturb, visible_stop_m=p.expert_visible_stop_m,
                                         face_turn_frac=p.expert_face_turn_frac, stop_views=views, decoy_views=decoys)
            t = Trajectory.load(d)
            ok += bool(t.success)
            steps += len(t.steps)
            folders.append(str(d))
            if progress and (k % 10 == 0 or k == len(specs)):
                print(f"  expert rollouts {k}/{len(specs)}", file=sys.stderr, flush=True)
    finally:
        if env is not None:
            env.close()
    return {"trajectories": folders, "expert_success": ok, "steps": steps}


__all__ = ["vln_options", "tiny_vln_episodes", "record_trajectories"]
