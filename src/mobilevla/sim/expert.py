"""Running the simulator's expert (``sim.expert_policy.ExpertPolicy``) on an episode, and
recording it.

``run_expert`` plays one episode with the expert (optionally with DART noise, ``Perturbation``),
fills in every step label's executed motion (``play_labelled``, the step loop, which takes the
``ExpertPolicy`` that chooses each command), and scores it with the task's own rule (QUARD:
``quard_success`` over the visited states; pick / pick_place: the object).
``record_expert_trajectory`` runs one episode and writes the trajectory folder of
``mobilevla.trajectory`` (rgb png, depth npy, points npy per step), with the extra stop views
and decoy views of ``sim.expert_views`` when asked for. The expert's names are re-exported here.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from ..trajectory import StepLabel, Trajectory, frame_paths
from ..types import TaskAction, executed_nav_command
from .episode import EpisodeSpec
from .expert_policy import QUARD_APPROACH_M, ExpertPolicy, Perturbation
from .expert_views import (
    DECOY_VIEWS_DIR,
    STOP_VIEWS_DIR,
    DecoyViews,
    StopViews,
    decoy_view_frames,
    record_decoy_views,
    record_stop_views,
    stop_view_frames,
)
from .navgrid import path_length
from .quard_rules import QuardGoal, QuardState, quard_success


def run_expert(env, episode: EpisodeSpec, on_step=None, perturb: Perturbation | None = None,
               visible_stop_m: float | None = None, face_turn_frac: float = 1.0) -> dict[str, Any]:
    """Run the expert to the end of ``episode``; ``on_step(obs, action, label)`` sees each decision.
    ``perturb``: inject random commands now and then during navigation (DART; ``Perturbation``).
    ``visible_stop_m``: VLN episodes stop once the goal landmark is this close and ahead in view;
    ``face_turn_frac``: the final turn toward it at most this fraction of the turn rate limit.
    Returns {"success", "stopped", "steps", "geodesic_distance_m", "positions", "labels", "info"}."""
    obs, info = env.reset(options={"episode": episode})
    expert = ExpertPolicy(env, visible_stop_m=visible_stop_m, face_turn_frac=face_turn_frac)
    expert.reset()
    labels, infos = play_labelled(env, expert, obs, info, episode.max_steps, on_step, perturb, episode.episode_id)
    info = infos[-1]
    return {
        "success": _task_success(env, episode, info, infos), "stopped": info["stopped"], "steps": info["step"],
        "geodesic_distance_m": info["geodesic_distance_m"], "positions": list(env.positions), "labels": labels, "info": info,
        "reference_path": expert.reference_path,
    }


def play_labelled(env, expert: ExpertPolicy, obs, info: dict[str, Any], max_steps: int, on_step=None,
                  perturb: Perturbation | None = None, perturb_key: str = "") -> tuple[list[StepLabel], list[dict[str, Any]]]:
    """Step ``env`` from the reset state ``(obs, info)`` with the commands ``expert`` chooses (the
    simulator's expert, or an ``ExpertPolicy`` whose ``_decide`` is another policy's, as
    ``data.plan_expert``'s), for at most ``max_steps`` steps or until the episode ends. Every
    step's label gets its step index, the executed motion and the skill outcome;
    ``on_step(obs, action, label)`` sees each decision before it is executed; ``perturb``
    injects DART noise while the expert navigates, drawn from ``perturb.rng(perturb_key)``.
    Returns ``(labels, infos)``: one label per step, the reset info then one info per step."""
    labels: list[StepLabel] = []
    infos = [info]
    cfg = env.config
    rng = perturb.rng(perturb_key) if perturb is not None else None
    missing = [b for b in (perturb.behaviors if perturb is not None else ()) if b not in env.robot.skills]
    if missing:
        raise ValueError(f"Perturbation.behaviors {missing} are not skills of the {env.robot.name} (it has {list(env.robot.skills)})")
    noise: list[TaskAction] = []
    for _ in range(max_steps):
        action, label = expert.act(info)
        label.step_index = info["step"]
        if rng is not None:
            # only while the expert navigates (never instead of a stop, a skill or the final turn)
            navigating = expert._phase == "nav" and action.behavior == "locomotion"
            if not navigating:
                noise = []
            elif (not noise and info["step"] > 0 and (perturb.min_goal_m <= 0 or info["geodesic_distance_m"] > perturb.min_goal_m)
                  and rng.random() < perturb.rate):
                noise = perturb.draw(rng, env.robot.limits)
            if noise:
                action = noise.pop(0)
                label.action, label.perturbed = action, True
        labels.append(label)
        if on_step is not None:
            on_step(obs, action, label)
        before = env.pose
        obs, r, term, trunc, info = env.step(action)
        infos.append(info)
        # the label describes what the robot did in this period (on_step saw the follower's command)
        label.nav_action = executed_nav_command(before, env.pose, info["action"]["behavior"], cfg.forward_step_m, cfg.turn_step_deg).text()
        if action.behavior != "locomotion":
            label.skill = dict(info["skill"])
        if term or trunc:
            break
    return labels, infos


def _task_success(env, ep: EpisodeSpec, info: dict[str, Any], infos: list[dict[str, Any]] | None = None) -> bool:
    if ep.task.startswith("quard_") and "quard" in ep.params:
        return _quard_success(ep, infos or [info])
    if ep.task == "pick":
        return info["held_object"] == ep.goal_object_id
    if ep.task == "pick_place":
        tid = ep.params.get("target_object_id")
        if info["held_object"] is not None or tid is None:
            return False
        pos = env.body.object_pos(ep.goal_object_id)
        fp = env.scene.object(tid).footprint()
        return fp[0] <= pos[0] <= fp[2] and fp[1] <= pos[1] <= fp[3]
    return bool(info["success"])


def _quard_success(ep: EpisodeSpec, infos: list[dict[str, Any]]) -> bool:
    """The QUARD rule of the episode's task over the visited states (as ``tasks.suites`` scores it)."""
    d = dict(ep.params["quard"])
    d["target_xy"] = tuple(d["target_xy"])
    goal = QuardGoal(**d)
    ball = ep.held_object
    states = []
    for i in infos:
        p = i["pose"]
        gait = "crawl" if (i.get("skill") or {}).get("name") == "crawl" else "walk"
        bxy = None
        if ball is not None and ball in (i.get("objects") or {}):
            bxy = tuple(i["objects"][ball][:2])
        states.append(QuardState(p.x, p.y, p.yaw, gait, bxy, i.get("held_object") == ball if ball else False))
    if goal.task == "unload":  # the suites read the ball at the end only
        states = [QuardState(s.x, s.y, s.yaw, s.gait, None, s.ball_held) for s in states[:-1]] + states[-1:]
    return bool(quard_success(goal, states)[0])


def save_step_frames(out: Path, step_index: int, obs) -> None:
    """Write a step's ego RGB, depth and points into a trajectory folder (``frame_paths``)."""
    from PIL import Image

    paths = frame_paths(step_index)
    Image.fromarray(obs.rgb[-1]).save(out / paths["rgb"], compress_level=1)
    np.save(out / paths["depth"], obs.depth[-1])
    np.save(out / paths["point"], obs.points)


def goal_description(env, episode: EpisodeSpec) -> str:
    """"the <colour> <category> in the <room>" of the episode's goal object or landmark ("" if none)."""
    goal_id = episode.goal_object_id or episode.params.get("goal_landmark")
    if not goal_id:
        return ""
    o = env.scene.object(goal_id)
    return f"the {o.color} {o.category} in the {o.room.replace('_', ' ')}"


def trajectory_extras(env, episode: EpisodeSpec, positions, reference_path, final_geodesic_m: float) -> dict[str, Any]:
    """The ``Trajectory.extras`` every recorded simulator trajectory carries."""
    return {
        "episode": episode.to_dict(), "positions": [[round(v, 4) for v in p] for p in positions],
        "reference_path": [[round(x, 4), round(y, 4)] for x, y in reference_path],
        "geodesic_start_m": round(float(env.geodesic_start_m), 4), "final_geodesic_m": round(float(final_geodesic_m), 4),
        "semantic_map": "semantic_map.json", "frames": bool(env.config.render), "control_period_s": env.config.control_period_s,
        "intrinsics": env.robot.intrinsics(env.config.image_size).to_dict(), "path_length_m": round(path_length(positions), 4),
    }


def record_expert_trajectory(env, episode: EpisodeSpec, out_dir, suite: str = "custom", perturb: Perturbation | None = None,
                             visible_stop_m: float | None = None, face_turn_frac: float = 1.0,
                             stop_views: StopViews | None = None, decoy_views: DecoyViews | None = None) -> Trajectory:
    """Run the expert on ``episode`` and write the trajectory folder (``mobilevla.trajectory``):
    trajectory.json, rgb/NNNN.png, depth/NNNN.npy, points/NNNN.npy, plus semantic_map.json.
    ``perturb``: DART noise injection (``Perturbation``); ``visible_stop_m``, ``face_turn_frac``:
    see ``run_expert``; ``stop_views``: extra views of a successful VLN stop (``StopViews``),
    listed in ``extras["stop_views"]`` (labels) with their files under ``stop_views/``;
    ``decoy_views``: hard negatives for that stop (``DecoyViews``), in ``extras["decoy_views"]``
    and ``decoy_views/``."""
    out = Path(out_dir)
    for sub in ("rgb", "depth", "points"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    render = env.config.render

    def save(obs, action, label):
        if render:
            save_step_frames(out, label.step_index, obs)

    res = run_expert(env, episode, on_step=save, perturb=perturb, visible_stop_m=visible_stop_m, face_turn_frac=face_turn_frac)
    (out / "semantic_map.json").write_text(json.dumps(env.scene.semantic_map()), encoding="utf-8")
    goal = goal_description(env, episode)
    views: list[StepLabel] = []
    decoys: list[StepLabel] = []
    stopped_ok = render and res["success"] and res["labels"] and res["labels"][-1].action.behavior == "stop"
    if stop_views is not None and stopped_ok:
        views = record_stop_views(env, episode, res["labels"][-1], out, stop_views)
    if decoy_views is not None and stopped_ok:
        decoys = record_decoy_views(env, episode, res["labels"], res["positions"], res["reference_path"], out, decoy_views,
                                    visible_stop_m=visible_stop_m, face_turn_frac=face_turn_frac)
    traj = Trajectory(
        episode_id=episode.episode_id, split=episode.split, embodiment=episode.robot, instruction=episode.instruction,
        scene_id=env.scene.scene_id, suite=suite, steps=res["labels"], success=bool(res["success"]), goal_description=goal,
        source="sim-expert",
        extras={
            **trajectory_extras(env, episode, res["positions"], res["reference_path"], res["geodesic_distance_m"]),
            **({"perturbation": asdict(perturb)} if perturb is not None else {}),
            **({"visible_stop_m": visible_stop_m} if visible_stop_m is not None else {}),
            **({"face_turn_frac": face_turn_frac} if face_turn_frac != 1.0 else {}),
            **({"stop_views": [asdict(v) for v in views], "stop_views_config": asdict(stop_views)} if stop_views is not None else {}),
            **({"decoy_views": [asdict(v) for v in decoys], "decoy_views_config": asdict(decoy_views)} if decoy_views is not None else {}),
        },
    )
    traj.save(out)
    return traj


__all__ = ["ExpertPolicy", "Perturbation", "StopViews", "record_stop_views", "stop_view_frames", "DecoyViews",
           "record_decoy_views", "decoy_view_frames", "run_expert", "play_labelled", "record_expert_trajectory", "save_step_frames",
           "goal_description", "trajectory_extras", "executed_nav_command", "QUARD_APPROACH_M",
           "STOP_VIEWS_DIR", "DECOY_VIEWS_DIR"]
