"""Closed-loop GRPO groups (``grpo.mode=closed_loop``; ours, beyond the paper): N rollouts of
the policy in the simulator from one training episode's start state and instruction.

Each update takes ``inputs_per_update`` start states (generated VLN episodes of the train
split, ``grpo.closed_loop``) and plays their B*N rollouts in lockstep, one env each: at every
step the prompts of the rollouts still running are sampled in one batched generation, the
frozen decoder turns each candidate's reasoning states into the action the env executes,
and the simulator expert (``sim.expert.ExpertPolicy``) labels the visited state, the target
of the paper's step rewards. The prompt is built as the evaluation's checkpoint policy builds
it: ``rgb_frames`` ego frames ``rgb_frame_stride`` steps apart (``history.frame_steps``), the depth and points of the current step, and the
last ``history_steps`` state-action pairs whose ``nav_action`` is the motion each step
produced (``history.prompt_history``).

With ``handover_m`` > 0 the simulator expert drives each rollout from the start until the goal
is at most that far along the geodesic (its actions enter the prompt history as the policy's
would, without a rationale), and the policy takes over there: the N rollouts of a group share
that state, and every term below counts from it (d_0 is the handover's distance). The group's
outcome then rests on the few decisions near the goal, where the policy's stops are decided.

A rollout's terms (``episode_terms``, on the env's per-step ``info``):

    S    = 1[stopped and d_T < 3 m]                     (the suite's success)
    P    = clip((d_0 - d_T) / d_0, -1, 1)                (progress along the geodesic; with
                                                          progress_needs_stop, min(P, 0) for a
                                                          rollout that never stops)
    SPL  = S * d_0 / max(p, d_0)                         (p = path length, d_0 = the shortest path)
    C    = (decisions whose step collided) / decisions
    R_mov, R_beh, R_fmt: the paper's step rewards, averaged over the rollout's decisions

    r = l_S S + l_P P + l_SPL SPL - l_C C + l_mov R_mov + l_beh R_beh + l_fmt R_fmt

The advantage is group-normalised over the N rollouts of a start state and given to every
token of every decision of the rollout; the update is offline GRPO's (``scoring.grpo_update``:
clipped surrogate, k3 KL to pi_ref, per-decision 1/L_j averaging over all decisions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch

from ..history import FrameHistory, history_entry, known_pose, nav_text, pose_list, prompt_history, reasoning_part
from ..schema import sim_extras
from ..types import Observation, TaskAction
from .grpo_math import combine_rewards, group_advantages
from .rewards import RewardConfig
from .rollout import _pad_cat, make_rollout
from .scoring import Sequences

EPISODE_TERMS = ("success", "progress", "spl", "collision")


def episode_terms(infos: Sequence[dict[str, Any]], success_m: float | None = None, progress_needs_stop: bool = False) -> dict[str, float]:
    """S, P, SPL and C of one rollout from its env infos (the reset's, then one per step).

    Each info needs ``geodesic_distance_m``, ``position`` ([x, y, ...]), ``stopped`` and
    (steps) ``collided``. ``success_m``: the success distance (default the suites' 3 m).
    ``progress_needs_stop``: a rollout that never stops keeps only its negative progress
    (walking away still costs; walking on without stopping earns nothing)."""
    if success_m is None:
        from ..tasks.suites import SUCCESS_DISTANCE_M

        success_m = SUCCESS_DISTANCE_M
    if not infos:
        raise ValueError("a rollout needs at least its reset info")
    d0, dT = float(infos[0]["geodesic_distance_m"]), float(infos[-1]["geodesic_distance_m"])
    success = float(bool(infos[-1].get("stopped")) and dT < success_m)
    progress = max(-1.0, min(1.0, (d0 - dT) / d0)) if d0 > 0 else float(dT <= 0)
    if progress_needs_stop and not infos[-1].get("stopped"):
        progress = min(progress, 0.0)
    xy = [(float(i["position"][0]), float(i["position"][1])) for i in infos]
    path = sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(xy, xy[1:]))
    spl = success * d0 / max(path, d0) if d0 > 0 else success
    steps = infos[1:]
    collision = sum(bool(i.get("collided")) for i in steps) / len(steps) if steps else 0.0
    return {"success": success, "progress": progress, "spl": spl, "collision": collision}


def rollout_reward_terms(cl, reward_cfg: RewardConfig) -> tuple[list[str], list[float]]:
    """Names and weights of a rollout's reward terms: the episode terms, then the enabled step terms."""
    step_names, _, step_weights = reward_cfg.functions()
    names = list(EPISODE_TERMS) + list(step_names)
    weights = [cl.lambda_success, cl.lambda_progress, cl.lambda_spl, -cl.lambda_collision] + list(step_weights)
    return names, weights


class PromptLane:
    """The prompt state of one rollout: RGB history, state-action history, the last pose."""

    def __init__(self, rgb_frames: int, history_steps: int, forward_step_m: float = 0.25, turn_step_deg: float = 15.0,
                 control_period_s: float = 0.25, frame_stride: int = 1):
        self.frames = FrameHistory(int(rgb_frames), int(frame_stride))  # as the data engine picks them
        self.history: list[dict[str, Any]] = []
        self.history_steps = int(history_steps)
        self.forward_step_m, self.turn_step_deg, self.control_period_s = forward_step_m, turn_step_deg, control_period_s
        self._pose = None
        self.t = 0

    def prepare(self, observation: Observation, info: dict[str, Any]) -> tuple[Observation, Any]:
        """(observation with the RGB history, history entries or None) for the processor."""
        for f in observation.rgb:
            self.frames.push(f)
        rgb = np.stack(self.frames.selected())  # (T, H, W, 3), the current frame last
        depth = None if observation.depth is None else np.repeat(observation.depth[-1:], len(rgb), axis=0)
        obs = Observation(rgb=rgb, depth=depth, points=observation.points, intrinsics=observation.intrinsics,
                          pose=observation.pose, points_frame=observation.points_frame, extras=sim_extras(info))
        pose = known_pose(observation, info)
        hist = prompt_history(self.history, self._pose, pose, self.history_steps, self.forward_step_m, self.turn_step_deg)
        self._pose = pose
        return obs, hist

    def record(self, action: TaskAction, observation: Observation, info: dict[str, Any], reasoning: str | None = None) -> None:
        """The decision taken (``reasoning``: its rationale or completion, for the entry's ``part``)."""
        self.history.append(history_entry(self.t, pose_list(observation, info), action, nav_text(action, self.control_period_s),
                                          reasoning_part(reasoning)))
        self.t += 1


def _action(velocity, behavior) -> TaskAction:
    """The env command of a candidate: hold still when no action could be read from it."""
    if velocity is None or behavior is None:
        return TaskAction(0.0, 0.0, 0.0, "locomotion")
    return TaskAction(*(float(v) if math.isfinite(v) else 0.0 for v in velocity), behavior)


class _Rollout:
    """One rollout being played: env, expert, prompt lane, and the decisions made so far."""

    def __init__(self, env, ep, cl, rgb_frames: int, max_steps: int, frame_stride: int = 1):
        from ..sim.expert import ExpertPolicy
        from ..tasks.suites import after_reset

        self.env, self.ep = env, ep
        self.obs, info = env.reset(options={"episode": ep.spec})
        after_reset(env)
        self.info = info
        self.infos = [info]
        self.expert = ExpertPolicy(env, visible_stop_m=cl.expert_visible_stop_m or None, face_turn_frac=cl.expert_face_turn_frac)
        self.expert.reset()
        c = env.config
        self.lane = PromptLane(rgb_frames, cl.history_steps, c.forward_step_m, c.turn_step_deg, c.control_period_s, frame_stride)
        self.budget = ep.max_steps  # env steps of the episode, the expert's included
        self.max_decisions = int(max_steps)  # the policy's decisions; 0 = the episode's budget
        self.rows: list[int] = []  # rows of this rollout's decisions in the collected step batches
        self.steps = 0  # env steps taken
        self.expert_steps = 0  # of which the expert's, before the handover
        self.done = self.budget <= 0
        if cl.handover_m > 0:
            self._expert_until(cl.handover_m)

    def _expert_until(self, handover_m: float) -> None:
        """Let the expert drive until the goal is at most ``handover_m`` away (or it would stop);
        the rollout's terms start at that state."""
        while not self.done and float(self.info["geodesic_distance_m"]) > handover_m:
            action, _ = self.expert.act(self.info)
            if action.behavior == "stop":
                break
            self.lane.prepare(self.obs, self.info)  # the frame and pose history, as when the policy acts
            self.expert_steps += 1
            self.apply(action)
        self.infos = [self.info]

    def example(self, processor) -> dict[str, Any]:
        """This state's prompt example, with the expert's decision as its action target."""
        target, _ = self.expert.act(self.info)
        obs, hist = self.lane.prepare(self.obs, self.info)
        return processor.encode(obs, self.ep.instruction, hist, action=target, granularity="step")

    def apply(self, action: TaskAction, reasoning: str | None = None) -> None:
        self.lane.record(action, self.obs, self.info, reasoning)
        self.obs, _, terminated, truncated, self.info = self.env.step(action)
        self.infos.append(self.info)
        self.steps += 1
        decisions = self.steps - self.expert_steps
        self.done = bool(terminated or truncated or self.steps >= self.budget
                         or (self.max_decisions > 0 and decisions >= self.max_decisions))


@dataclass
class ClosedLoopBatch:
    """The rollouts of one update: R = B*N rollouts (grouped by start state), M decisions."""

    sequences: Sequences  # (M) decisions, rollout-major
    rollout_of_row: torch.Tensor  # (M,) long: the rollout of each decision
    per_func: torch.Tensor  # (R, K) reward terms per rollout (names)
    rewards: torch.Tensor  # (R,)
    advantages: torch.Tensor  # (R,)
    frac_zero_std: float
    names: list[str]
    weights: list[float]
    num_generations: int
    episode_ids: list[str]  # (R,)
    start_poses: list[list[float]]  # (R,) [x, y, yaw] where the policy takes over (after reset, or the handover)
    steps: list[int]  # (R,) decisions per rollout
    timing_s: dict[str, float] = field(default_factory=dict)
    group_std: torch.Tensor | None = None  # (B,) reward std of each group
    expert_steps: list[int] = field(default_factory=list)  # (R,) the expert's steps before the handover

    @property
    def row_advantages(self) -> torch.Tensor:
        return self.advantages[self.rollout_of_row]  # (M,)


class ClosedLoopGroups:
    """The start-state pool, the envs, and ``collect``: one update's groups of rollouts."""

    def __init__(self, g, image_size: int):
        from ..tasks.vln_suite import SHAPES, TINY_MAX_STEPS

        cl = g.closed_loop
        if cl.suite not in ("r2r", "rxr"):
            raise ValueError(f"grpo.closed_loop.suite must be r2r or rxr, got {cl.suite!r}")
        if cl.shape not in SHAPES:
            raise ValueError(f"grpo.closed_loop.shape must be one of {sorted(SHAPES)}, got {cl.shape!r}")
        if cl.episodes < 1:
            raise ValueError(f"grpo.closed_loop.episodes must be >= 1, got {cl.episodes}")
        if not cl.handover_m >= 0:
            raise ValueError(f"grpo.closed_loop.handover_m must be >= 0 (0: the policy drives from the start), got {cl.handover_m}")
        self.g, self.cl = g, cl
        self.image_size = int(image_size)
        self.budget = TINY_MAX_STEPS if cl.shape == "tiny" else None
        self._episodes: dict[int, Any] = {}
        self._envs: list[Any] = []

    def __len__(self) -> int:
        return self.cl.episodes

    def episode(self, k: int):
        """Train-split episode ``k`` of the generated suite (the same whatever the pool size)."""
        if not 0 <= k < self.cl.episodes:
            raise IndexError(f"start state {k} outside the pool of {self.cl.episodes}")
        if k not in self._episodes:
            from ..tasks.suites import VLN_MAX_STEPS, generated_vln_episodes
            from ..tasks.vln_suite import SHAPES

            self._episodes[k] = generated_vln_episodes(self.cl.suite, "train", 1, SHAPES[self.cl.shape],
                                                       max_steps=self.budget or VLN_MAX_STEPS, offset=k)[0]
        return self._episodes[k]

    def envs(self, n: int) -> list[Any]:
        from ..tasks.suites import make_env

        while len(self._envs) < n:
            self._envs.append(make_env("go2", self.image_size, render=True))
        return self._envs[:n]

    def close(self) -> None:
        envs, self._envs = self._envs, []
        for env in envs:
            env.close()

    @torch.no_grad()
    def collect(self, policy, starts: Sequence[int], generator: torch.Generator, reward_cfg: RewardConfig) -> ClosedLoopBatch:
        """Play N rollouts from each start state in ``starts`` in lockstep; score them."""
        import time

        g, N = self.g, self.g.num_generations
        eps = [self.episode(int(k)) for k in starts]
        if any(ep.robot != "go2" for ep in eps):
            raise ValueError("closed-loop GRPO plays go2 VLN episodes")
        t0 = time.perf_counter()
        plays = [_Rollout(env, ep, self.cl, policy.cfg.model.rgb_frames, self.cl.max_steps, policy.cfg.model.rgb_frame_stride)
                 for env, ep in zip(self.envs(len(eps) * N), [ep for ep in eps for _ in range(N)])]
        start_poses = [pose_list(p.obs, p.info) for p in plays]
        exs: list[dict[str, Any]] = []
        parts: dict[str, list[torch.Tensor]] = {"ids": [], "mask": [], "rea": [], "step": []}
        while True:
            live = [p for p in plays if not p.done]
            if not live:
                break
            batch = [p.example(policy.processor) for p in live]
            r = make_rollout(policy, batch, reward_cfg, 1, sample=True, temperature=g.temperature, top_p=g.top_p,
                             max_new_tokens=g.max_new_tokens, generator=generator, batched=True, action_source=g.action_source)
            for j, p in enumerate(live):
                p.rows.append(len(exs) + j)
                p.apply(_action(r.pred_velocity[j], r.pred_behavior[j]), r.texts[j])
            exs += r.examples
            parts["ids"].append(r.completion_ids)
            parts["mask"].append(r.completion_mask)
            parts["rea"].append(r.reasoning_mask)
            parts["step"].append(r.per_func)
        t1 = time.perf_counter()
        ids, mask, rea = (_pad_cat(parts[k], v) for k, v in (("ids", policy.processor.pad_id), ("mask", False), ("rea", False)))
        step_terms = torch.cat(parts["step"])  # (M, K_step) per decision, NaN = no target
        names, weights = rollout_reward_terms(self.cl, reward_cfg)
        rows = []
        for p in plays:
            ep_terms = episode_terms(p.infos, progress_needs_stop=self.cl.progress_needs_stop)
            per_step = step_terms[p.rows] if p.rows else torch.full((1, step_terms.shape[1]), float("nan"))
            rows.append([ep_terms[k] for k in EPISODE_TERMS] + torch.nanmean(per_step, 0).tolist())
        per_func = torch.tensor(rows, dtype=torch.float32)  # (R, K)
        rewards = combine_rewards(per_func, weights)
        adv, gstats = group_advantages(rewards, N, g.adv_eps, scale=g.scale_rewards == "group")
        order = [row for p in plays for row in p.rows]  # rollout-major
        rollout_of_row = torch.tensor([k for k, p in enumerate(plays) for _ in p.rows], dtype=torch.long)
        seqs = Sequences([exs[i] for i in order], ids[order], mask[order], rea[order], group_size=1)
        return ClosedLoopBatch(
            sequences=seqs, rollout_of_row=rollout_of_row, per_func=per_func, rewards=rewards, advantages=adv,
            frac_zero_std=gstats.frac_zero_std, group_std=gstats.std, names=names, weights=weights, num_generations=N,
            episode_ids=[p.ep.episode_id for p in plays], start_poses=start_poses, steps=[len(p.rows) for p in plays],
            expert_steps=[p.expert_steps for p in plays],
            timing_s={"play": t1 - t0, "score": time.perf_counter() - t1},
        )


__all__ = ["EPISODE_TERMS", "episode_terms", "rollout_reward_terms", "PromptLane", "ClosedLoopBatch", "ClosedLoopGroups"]
