"""Policy rollouts labelled by the simulator's expert: the data engine's second trajectory source
(DAgger, Ross et al. 2011, as VLN-CE's baselines use it).

A trained checkpoint drives the robot on training episodes; at every visited state the
privileged expert writes the label it would act on there: the simulator's expert
(``sim.expert.ExpertPolicy``) on navigation and QUARD episodes, the G1 plan's oracle labelled by
``data.plan_expert.PlanLabeller`` on G1 trials (its stages replan from wherever the robot is,
and a skill stage waits until that skill has run). With probability ``beta`` the expert's
command is executed instead of the policy's (VLN-CE's ``p``; ``beta = 1`` is plain expert
data). Each rollout is written as a trajectory folder (``mobilevla.trajectory``,
``source = "policy-rollout"``) whose step ``action`` is the expert's label, whose
``nav_action`` is the motion actually executed and whose ``executed`` is the policy's command
where that one ran, so the data engine's step records pair the states and executed-command
history (behaviors included) the policy will really see with the expert's decision there.
Episodes are played in lockstep (one batched model call per step, batch-invariant, one robot
per batch), and a folder with ``trajectory.json`` is skipped when run again.

    from mobilevla.eval.rollouts import record_policy_rollouts
    folders = record_policy_rollouts("runs/x/sft-action-*/final", episodes, "runs/x/dagger-1", beta=0.5)
"""

from __future__ import annotations

import json
import random
import sys
from pathlib import Path
from typing import Any, Sequence

from ..trajectory import Trajectory
from ..types import TaskAction, executed_nav_command

SOURCE = "policy-rollout"


def record_policy_rollouts(checkpoint: str | Path, episodes: Sequence[Any], out: str | Path, *, beta: float = 0.5,
                           seed: int = 0, batch: int = 16, image_size: int = 64, visible_stop_m: float | None = None,
                           face_turn_frac: float = 1.0, max_steps: int | None = None, progress: bool = False,
                           executor: Any = None, workers: int = 1) -> list[str]:
    """Roll ``checkpoint`` out on ``episodes`` (``EvalEpisode``), label every state with the
    expert, write ``out/<episode_id>/``; returns the trajectory folders in episode order.
    ``max_steps``: cap each rollout (None: the episode's own budget). ``executor``
    (``mobilevla.executor``, default local) and ``workers``: one task per ``batch`` episodes,
    each writing its folders (on a cluster, ``out`` must be a filesystem every node sees)."""
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta must be in [0, 1], got {beta}")
    from ..executor import as_executor, iter_chunks, map_unordered
    from .model_policy import episode_stem, load_checkpoint_policy
    from .runner import _POOL

    out = Path(out)
    load_checkpoint_policy(checkpoint, "decoder")  # fail early on a bad checkpoint
    folders = [out / episode_stem(e.episode_id) for e in episodes]
    todo = [e for e, f in zip(episodes, folders) if not (f / "trajectory.json").exists()]
    # one robot per lockstep batch (a batch shares one pool of envs)
    chunks = [c for robot in sorted({e.robot for e in todo}) for c in iter_chunks([e for e in todo if e.robot == robot], batch)]
    ex = as_executor(executor)
    in_process = ex.kind == "local" and workers <= 1
    opts = dict(checkpoint=str(Path(checkpoint).resolve()), out=str(out.resolve()), beta=beta, seed=seed, image_size=image_size,
                visible_stop_m=visible_stop_m, face_turn_frac=face_turn_frac, max_steps=max_steps, label=str(checkpoint))
    done = 0
    try:
        for names in map_unordered(_rollout_chunk, chunks, workers=workers, executor=ex, extra=(opts,)):
            done += len(names)
            if progress:
                print(f"  policy rollouts {done}/{len(todo)}", file=sys.stderr, flush=True)
    finally:
        if in_process:
            _POOL.close()
    return [str(f) for f in folders]


def _rollout_chunk(chunk: Sequence[Any], opts: dict[str, Any]) -> list[str]:
    """One task: roll the checkpoint out on ``chunk`` in lockstep; returns the folder names."""
    from .model_policy import CheckpointPolicy, episode_stem, load_checkpoint_policy
    from .runner import _POOL

    model = load_checkpoint_policy(opts["checkpoint"], "decoder")
    out = Path(opts["out"])
    envs = _POOL.get(chunk[0].robot, len(chunk), opts["image_size"], True)
    lanes = [CheckpointPolicy(seed=opts["seed"], model=model, action_interface="decoder") for _ in chunk]
    pairs = [(e, out / episode_stem(e.episode_id)) for e in chunk]
    _play(envs, lanes, pairs, opts["beta"], opts["seed"], opts["visible_stop_m"], opts["face_turn_frac"], opts["label"],
          opts["max_steps"])
    return [f.name for _, f in pairs]


class _Lane:
    """One episode being rolled out: env, expert, the policy's lane, its labels."""

    def __init__(self, env, policy, ep, folder: Path, beta: float, seed: int, visible_stop_m, face_turn_frac, max_steps=None):
        from ..sim.expert import ExpertPolicy
        from ..tasks.suites import after_reset

        self.env, self.policy, self.ep, self.folder = env, policy, ep, folder
        for sub in ("rgb", "depth", "points"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        self.obs, self.info = env.reset(options={"episode": ep.spec})
        after_reset(env)
        policy.reset(ep)
        if ep.suite == "g1":  # the trial's plan carried out by the oracle, labelled as the expert labels
            from ..data.plan_expert import plan_labeller

            self.expert = plan_labeller(env, ep)
        else:
            self.expert = ExpertPolicy(env, visible_stop_m=visible_stop_m, face_turn_frac=face_turn_frac)
            self.expert.reset()
        self.infos = [self.info]
        self.rng = random.Random(f"{seed}:{ep.episode_id}")
        self.beta = beta
        self.limit = ep.max_steps if max_steps is None else min(ep.max_steps, max_steps)
        self.labels: list[Any] = []
        self.expert_steps = 0
        self.done = False

    def step(self, policy_action: TaskAction) -> None:
        from ..sim.expert import save_step_frames

        env, cfg = self.env, self.env.config
        expert_action, label = self.expert.act(self.info)
        label.step_index = self.info["step"]
        save_step_frames(self.folder, label.step_index, self.obs)
        use_expert = self.rng.random() < self.beta
        self.expert_steps += use_expert
        action = expert_action if use_expert else policy_action
        if not use_expert:
            label.executed = policy_action
        before = env.pose
        self.obs, _, term, trunc, self.info = env.step(action)
        self.infos.append(self.info)
        label.nav_action = executed_nav_command(before, env.pose, self.info["action"]["behavior"], cfg.forward_step_m,
                                                cfg.turn_step_deg).text()
        if expert_action.behavior != "locomotion" and action is expert_action:
            label.skill = dict(self.info["skill"])
        self.labels.append(label)
        self.done = term or trunc or len(self.labels) >= self.limit

    def save(self, checkpoint: str) -> None:
        from ..sim.expert import goal_description, trajectory_extras
        from ..tasks.suites import SUCCESS_DISTANCE_M

        env, ep, info = self.env, self.ep, self.info
        extras: dict[str, Any] = {}
        if ep.suite == "g1":  # the suite's G1 rule (Nav. and Manip. in the same trial), as the plan's demonstrations store it
            from ..data.plan_expert import g1_extras
            from ..tasks.suites import score_episode

            score = score_episode(ep, self.infos, env)
            success = bool(score["success"])
            extras = g1_extras(ep, score)
        else:
            success = bool(info["stopped"] and info["geodesic_distance_m"] < SUCCESS_DISTANCE_M)
        (self.folder / "semantic_map.json").write_text(json.dumps(env.scene.semantic_map()), encoding="utf-8")
        ref = [tuple(p) for p in ep.spec.reference_path] if ep.spec.reference_path else list(self.expert.reference_path)
        traj = Trajectory(
            episode_id=ep.spec.episode_id, split=ep.spec.split, embodiment=ep.spec.robot, instruction=ep.spec.instruction,
            scene_id=env.scene.scene_id, suite=ep.suite, steps=self.labels, success=success,
            goal_description=goal_description(env, ep.spec), source=SOURCE,
            extras={**trajectory_extras(env, ep.spec, env.positions, ref, info["geodesic_distance_m"]), **extras,
                    "rollout": {"checkpoint": checkpoint, "beta": self.beta, "expert_steps": self.expert_steps}},
        )
        traj.save(self.folder)


def _play(envs, policies, chunk, beta, seed, visible_stop_m, face_turn_frac, checkpoint: str, max_steps) -> None:
    lanes = [_Lane(env, pol, ep, folder, beta, seed, visible_stop_m, face_turn_frac, max_steps)
             for env, pol, (ep, folder) in zip(envs, policies, chunk)]
    model = policies[0].model
    while True:
        live = [ln for ln in lanes if not ln.done]
        if not live:
            break
        prep = [ln.policy.prepare(ln.obs, ln.info) for ln in live]
        outs = model.act_batch([p[0] for p in prep], [p[1] for p in prep], [p[2] for p in prep])
        for ln, o in zip(live, outs):
            o = ln.policy.finish(o, ln.obs, ln.info)
            ln.step(o.action)
    for ln in lanes:
        ln.save(checkpoint)


__all__ = ["record_policy_rollouts", "SOURCE"]
