"""G1 mobile-manipulation demonstrations: the suite's plan drives the robot, the simulator
expert's labeller describes every step.

A G1 episode (``tasks.manipulation.g1_episode``) comes with a plan of stages: walk to the
target's manipulation site, a precise approach to the stand point and heading, reach, grasp,
lift (a second lift when the destination is higher), walk to the place site carrying the
object so that it ends over the place point, and place. ``tasks.oracle.TaskOracle`` carries
the plan out through ``env.step`` like any policy; ``PlanLabeller`` (an ``ExpertPolicy`` whose
decisions are the oracle's, played by ``sim.expert.play_labelled``) writes each step's ``StepLabel`` exactly as the expert labels its
own: objects in view, progress and geodesic distance to the site, the next turn, the free
distance ahead, the room, the executed motion and skill outcome. The episode's success is the
suite's G1 rule (``tasks.suites.score_episode``: Nav. and Manip. in the same episode), stored
with the Nav. / Manip. outcome and failure cause in ``extras["g1"]``.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ..sim.expert import ExpertPolicy, Perturbation, goal_description, play_labelled, save_step_frames, trajectory_extras
from ..tasks.oracle import TaskOracle
from ..tasks.suites import after_reset, score_episode
from ..trajectory import Trajectory
from ..types import TaskAction


class PlanLabeller(ExpertPolicy):
    """The expert's step labels with the oracle's commands (the G1 plan) as the decisions."""

    def __init__(self, env, oracle: TaskOracle):
        super().__init__(env)
        self.oracle = oracle

    def _decide(self, info: dict[str, Any]) -> TaskAction:
        return self.oracle.act(None, info)


def plan_labeller(env, episode) -> PlanLabeller:
    """The labeller of ``episode``'s plan on ``env`` (just reset to it), ready for its first step."""
    oracle = TaskOracle()
    oracle.bind(env)
    oracle.reset(episode)
    labeller = PlanLabeller(env, oracle)
    labeller.reset()
    return labeller


def g1_extras(episode, score: dict[str, Any]) -> dict[str, Any]:
    """A G1 trajectory's ``extras``: the suite's outcome (``score_episode``) and the plan."""
    return {"g1": {k: score[k] for k in ("scenario", "task", "nav_success", "manip_success", "failure", "stages_done")},
            "plan": episode.plan}


def record_plan_trajectory(env, episode, out_dir, suite: str = "g1", perturb: Perturbation | None = None) -> Trajectory:
    """Play ``episode`` (a ``tasks.suites.EvalEpisode`` with its plan) with the oracle and write
    the trajectory folder (``mobilevla.trajectory`` format plus ``semantic_map.json``).
    ``perturb``: inject commands while the plan walks (``sim.expert.Perturbation``, e.g. a
    premature reach); the oracle carries on from wherever they leave the robot."""
    spec = episode.spec
    if not episode.plan:
        raise ValueError(f"episode {episode.episode_id!r} has no plan to demonstrate (G1 episodes carry one)")
    out = Path(out_dir)
    for sub in ("rgb", "depth", "points"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    obs, info = env.reset(options={"episode": spec})
    after_reset(env)
    labeller = plan_labeller(env, episode)

    def save(obs, action, label):
        if env.config.render:
            save_step_frames(out, label.step_index, obs)

    labels, infos = play_labelled(env, labeller, obs, info, spec.max_steps, on_step=save, perturb=perturb,
                                  perturb_key=spec.episode_id)
    info = infos[-1]
    score = score_episode(episode, infos, env)
    (out / "semantic_map.json").write_text(json.dumps(env.scene.semantic_map()), encoding="utf-8")
    traj = Trajectory(
        episode_id=spec.episode_id, split=spec.split, embodiment=spec.robot, instruction=spec.instruction,
        scene_id=env.scene.scene_id, suite=suite, steps=labels, success=bool(score["success"]),
        goal_description=goal_description(env, spec), source="sim-expert",
        extras={**trajectory_extras(env, spec, list(env.positions), labeller.reference_path, info["geodesic_distance_m"]),
                **g1_extras(episode, score), **({"perturbation": asdict(perturb)} if perturb is not None else {})},
    )
    traj.save(out)
    return traj


__all__ = ["PlanLabeller", "plan_labeller", "g1_extras", "record_plan_trajectory"]
