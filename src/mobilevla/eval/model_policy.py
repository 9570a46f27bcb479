"""A trained checkpoint as a policy of the evaluation runner (``eval.runner``).

``CheckpointPolicy`` implements the runner's policy interface (``reset(episode)``,
``act(observation, info) -> PolicyOutput``) on top of ``MobileVLAPolicy.act``:

* the prompt is built exactly as the data engine builds its step samples: ``Mode: step``, the
  episode's instruction, and the last ``history_steps`` state-action pairs
  (``{"step", "pose", "action", "nav_action"}``, ``data.requests._history``), where a step's
  ``nav_action`` is the motion it produced, measured from the poses before and after it
  (``types.executed_nav_command``, how the simulator expert labels its steps; before that
  is known, the command the action amounts to);
* the RGB history is ``rgb_frames`` ego frames ``rgb_frame_stride`` steps apart (the current one
  last; ``history.FrameHistory``), as the step
  records' ``observation.rgb.paths`` hold them;
* the action interface is selectable: ``"decoder"`` (the learned reasoning-conditioned
  decoder) or ``"parsing"`` (deterministic parsing of the answer text, the paper's baseline);
* a stop can be made to await its confirmation (``stop_confirmations``, default the checkpoint
  config's ``model.stop_confirmations``; ``history.StopConfirmation``): the robot takes one
  forward step instead, and the stop is obeyed when the next decision says stop again; the
  episode log lists those steps (``deferred_stops``);
* greedy decoding by default; with ``sample=True`` the generator is seeded from
  ``(seed, episode_id)``, so results do not depend on the number of workers.

With ``trace_dir`` set, every step is also written to ``trace_dir/<episode_id>.jsonl``
(reasoning, answer, raw text, action, well-formedness, per-stage timings) and, with
``save_frames``, the ego frame to ``trace_dir/<episode_id>/NNNN.png``: the per-episode HTML
pages of ``eval.report`` are built from these. A trace is rewritten when its episode restarts,
so resumed runs stay consistent.

Use it with ``run_checkpoint`` (the runner, ``eval.runner.run``: lockstep ``play_batch``, logs,
resume and metrics, on rendering envs, in this process, spawned workers or on Ray)::

    from mobilevla.eval.model_policy import run_checkpoint
    metrics = run_checkpoint("runs/x/grpo/final", suite="r2r", out="runs/x/eval", workers=2)

``"checkpoint"`` is in the runner's registry (imported on first use), so
``run_suite(RunConfig(policy="checkpoint", policy_options={"checkpoint": DIR}))`` works too;
the runner renders for this policy (``needs_render``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any, Sequence

from ..history import FrameHistory, StopConfirmation, TurnCommitment, check_stop_confirmations, check_turn_commitment, history_entry, known_pose, nav_text, pose_list, prompt_history, reasoning_part
from ..schema import sim_extras
from ..types import PolicyOutput, TaskAction

INTERFACES = ("decoder", "parsing")
_CACHE: dict[tuple[str, str], Any] = {}  # one loaded model per (checkpoint, interface) and process


def load_checkpoint_policy(path: str | os.PathLike, action_interface: str = "decoder", threads: int = 0):
    """``MobileVLAPolicy.from_pretrained`` once per process (the runner builds one policy per episode)."""
    if action_interface not in INTERFACES:
        raise ValueError(f"action_interface must be one of {list(INTERFACES)}, got {action_interface!r}")
    key = (str(Path(path).resolve()), action_interface)
    pol = _CACHE.get(key)
    if pol is None:
        import torch

        if threads > 0:
            torch.set_num_threads(threads)
        from ..model import MobileVLAPolicy

        p = Path(path)
        if not (p / "model.safetensors").exists() and (p / "final" / "model.safetensors").exists():
            p = p / "final"  # a training run folder
        pol = MobileVLAPolicy.from_pretrained(p)
        pol.action_interface = action_interface
        _CACHE[key] = pol
    return pol


def _r(x: float, n: int = 2) -> float:
    return round(float(x), n) + 0.0


class CheckpointPolicy:
    """A ``MobileVLAPolicy`` checkpoint behind the runner's policy interface."""

    name = "checkpoint"
    needs_env = False
    needs_render = True  # the runner renders RGB-D observations for it

    def __init__(
        self,
        seed: int = 0,
        checkpoint: str | None = None,
        action_interface: str = "decoder",
        history_steps: int = 4,
        sample: bool = False,
        temperature: float = 1.0,
        max_new_tokens: int | None = None,
        goal_claim_min_prob: float | None = None,
        stop_confirmations: int | None = None,
        turn_commitment: bool | None = None,
        write_answer: bool | None = None,
        control_period_s: float = 0.25,
        forward_step_m: float = 0.25,
        turn_step_deg: float = 15.0,
        trace_dir: str | None = None,
        save_frames: bool = False,
        threads: int = 0,
        modalities: Sequence[str] | None = None,
        model: Any = None,
        _lane: bool = False,
    ):
        if model is None and not checkpoint:
            raise ValueError("CheckpointPolicy needs checkpoint=DIR (or model=a MobileVLAPolicy)")
        self._opts = dict(action_interface=action_interface, history_steps=history_steps, sample=sample, temperature=temperature,
                          max_new_tokens=max_new_tokens, goal_claim_min_prob=goal_claim_min_prob, stop_confirmations=stop_confirmations,
                          turn_commitment=turn_commitment, write_answer=write_answer,
                          control_period_s=control_period_s, forward_step_m=forward_step_m,
                          turn_step_deg=turn_step_deg, trace_dir=trace_dir,
                          save_frames=save_frames, modalities=modalities)
        self._lane = _lane
        self.lanes: dict[str, "CheckpointPolicy"] = {}
        self.seed = int(seed)
        self.model = model if model is not None else load_checkpoint_policy(checkpoint, action_interface, threads)
        if model is not None:
            self.model.action_interface = action_interface
        self.action_interface = action_interface
        self.history_steps = int(history_steps)
        self.sample = bool(sample)
        self.temperature = float(temperature)
        self.max_new_tokens = max_new_tokens
        # the answer text after </think>: the parsing interface reads it; the decoder reads the
        # reasoning's states only, so by default its generation stops at </think> (same actions,
        # about a fifth fewer tokens; the traces' answers are then empty)
        self.write_answer = action_interface != "decoder" if write_answer is None else bool(write_answer)
        if not self.write_answer and action_interface != "decoder":
            raise ValueError("write_answer=False needs action_interface='decoder' (the parsing interface reads the answer)")
        self.goal_claim_min_prob = goal_claim_min_prob  # None: the checkpoint config's (generation.GoalClaimRule)
        if goal_claim_min_prob:  # a bad floor (out of [0, 1), or words the tokenizer splits) fails here, before any episode
            from ..model.generation import GoalClaimRule

            GoalClaimRule(self.model.tokenizer, goal_claim_min_prob)
        self.control_period_s = float(control_period_s)
        self.forward_step_m = float(forward_step_m)
        self.turn_step_deg = float(turn_step_deg)
        m = self.model.cfg.model
        # a stop obeyed only when confirmed (history.StopConfirmation); None: the checkpoint config's
        confirmations = m.stop_confirmations if stop_confirmations is None else stop_confirmations
        self.stop_rule = StopConfirmation(confirmations, self.forward_step_m, self.control_period_s)
        # a turn on the spot that keeps its direction (history.TurnCommitment); None: the checkpoint config's
        self.turn_rule = TurnCommitment(m.turn_commitment if turn_commitment is None else turn_commitment, self.control_period_s)
        self._pose = None  # the pose at the previous decision (None: unknown)
        self.trace_dir = Path(trace_dir) if trace_dir else None
        self.save_frames = bool(save_frames)
        self.modalities = tuple(modalities) if modalities is not None else None  # rgb, depth, point
        self.frames = FrameHistory(m.rgb_frames, m.rgb_frame_stride)  # as the data engine picks them (history.frame_steps)
        self.history: list[dict[str, Any]] = []
        self.instruction = ""
        self.episode_id = ""
        self.robot: str | None = None  # the episode's embodiment (reset)
        self.t = 0
        self.generator = None

    # ------------------------------------------------------------------ runner interface
    def reset(self, episode: Any) -> None:
        self.episode_id = str(getattr(episode, "episode_id", ""))
        # the episode's robot: the model acts with that robot's behaviors only (MobileVLAPolicy.act_batch)
        self.robot = getattr(episode, "robot", None) or getattr(getattr(episode, "spec", None), "robot", None)
        self.instruction = episode_instruction(episode)
        self.frames.reset()
        self.history = []
        self.t = 0
        self._pose = None
        self.stop_rule.reset()
        self.turn_rule.reset()
        if self.sample:
            import torch

            self.generator = torch.Generator().manual_seed(_stable_seed(f"{self.seed}:{self.episode_id}"))
        if self.trace_dir is not None:
            self.trace_dir.mkdir(parents=True, exist_ok=True)
            self._trace_path().write_text("", encoding="utf-8")
        if not self._lane:  # per-episode state for the runner's batched play (act_batch)
            lane = CheckpointPolicy(seed=self.seed, model=self.model, _lane=True, **self._opts)
            lane.reset(episode)
            self.lanes[self.episode_id] = lane

    def act_batch(self, observations: Sequence[Any], infos: Sequence[dict[str, Any]]) -> list[PolicyOutput]:
        """The runner's batched interface (``RunConfig.batch_envs > 1``): one generation call for
        the episodes still running; each row's episode is ``info["episode_id"]``."""
        lanes = [self.lanes[str(i.get("episode_id"))] for i in infos]
        prep = [ln.prepare(o, i) for ln, o, i in zip(lanes, observations, infos)]
        outs = self.model.act_batch([p[0] for p in prep], [p[1] for p in prep], [p[2] for p in prep],
                                    sample=self.sample, **lanes[0].gen_kwargs())
        return [ln.finish(out, o, i) for ln, out, o, i in zip(lanes, outs, observations, infos)]

    def release(self, episode_ids: Sequence[str]) -> None:
        """Forget the per-episode state of ended episodes (the runner calls it as each ends)."""
        for e in episode_ids:
            self.lanes.pop(str(e), None)

    def prepare(self, observation: Any, info: dict[str, Any]) -> tuple[Any, str, Any]:
        """(observation with the RGB history, instruction, history) for ``MobileVLAPolicy.act_batch``."""
        import numpy as np

        from ..types import Observation

        for f in observation.rgb:
            self.frames.push(f)
        rgb = np.stack(self.frames.selected())  # (T, H, W, 3), the current frame last
        keep = self.modalities
        depth = None
        if observation.depth is not None and (keep is None or "depth" in keep):
            depth = np.repeat(observation.depth[-1:], len(rgb), axis=0)  # the processor reads the last one
        obs = Observation(
            rgb=rgb,
            depth=depth,
            points=observation.points if keep is None or "point" in keep else None,
            intrinsics=observation.intrinsics, pose=observation.pose, points_frame=observation.points_frame,
            extras=sim_extras(info, {"embodiment": self.robot} if self.robot else {}),
        )
        pose = known_pose(observation, info)
        hist = prompt_history(self.history, self._pose, pose, self.history_steps, self.forward_step_m, self.turn_step_deg)
        self._pose = pose
        return obs, self.instruction, hist

    def gen_kwargs(self) -> dict[str, Any]:
        kw: dict[str, Any] = {"write_answer": self.write_answer}
        if self.max_new_tokens:
            kw["max_new_tokens"] = int(self.max_new_tokens)
        if self.goal_claim_min_prob is not None:
            kw["goal_claim_min_prob"] = float(self.goal_claim_min_prob)
        if self.sample:
            kw.update(generator=self.generator, temperature=self.temperature)
        return kw

    def finish(self, out: PolicyOutput, observation: Any, info: dict[str, Any]) -> PolicyOutput:
        """Record the decision (history, trace); returns the output with a finite action."""
        action = _finite_action(out.action)
        if action is not out.action:
            out = PolicyOutput(out.reasoning, out.answer, action, out.raw, out.behavior_probs, out.timing_ms, False)
        executed = self.stop_rule(action)
        if executed is not action:  # a stop that awaits its confirmation: one forward step instead
            action = executed
            out = dataclasses.replace(out, action=executed, deferred_stop=True)
        turned = self.turn_rule(action)
        if turned is not action:  # a turn on the spot against the one under way: the turn goes on
            action = turned
            out = dataclasses.replace(out, action=turned, committed_turn=True)
        pose = pose_list(observation, info)
        if self.trace_dir is not None:
            self._write_trace(out, pose, observation)
        self.history.append(history_entry(self.t, pose, action, nav_text(action, self.control_period_s), reasoning_part(out.reasoning)))
        self.t += 1
        return out

    def act(self, observation: Any, info: dict[str, Any]) -> PolicyOutput:
        obs, ins, hist = self.prepare(observation, info)
        out = self.model.act(obs, ins, hist, sample=self.sample, **self.gen_kwargs())
        return self.finish(out, observation, info)

    # ------------------------------------------------------------------ traces
    def _trace_path(self) -> Path:
        return self.trace_dir / f"{episode_stem(self.episode_id)}.jsonl"

    def _write_trace(self, out: PolicyOutput, pose: list[float], observation: Any) -> None:
        row = {
            "step": self.t, "pose": [_r(v, 3) for v in pose], "reasoning": out.reasoning, "answer": out.answer,
            "raw": out.raw, "action": out.action.to_dict(), "well_formed": bool(out.well_formed),
            "timing_ms": {k: round(float(v), 3) for k, v in out.timing_ms.items()},
            "behavior_probs": {k: round(float(v), 4) for k, v in out.behavior_probs.items()},
        }
        if out.deferred_stop:
            row["deferred_stop"] = True
        if out.committed_turn:
            row["committed_turn"] = True
        if self.t == 0:
            row["instruction"] = self.instruction
        if self.save_frames:
            import imageio.v3 as iio

            d = self.trace_dir / episode_stem(self.episode_id)
            d.mkdir(parents=True, exist_ok=True)
            name = f"{self.t:04d}.png"
            iio.imwrite(d / name, observation.rgb[-1])
            row["frame"] = f"{episode_stem(self.episode_id)}/{name}"
        with open(self._trace_path(), "a", encoding="utf-8") as fh:
            fh.write(json.dumps(row, allow_nan=False) + "\n")


def episode_instruction(episode: Any) -> str:
    for obj in (episode, getattr(episode, "spec", None)):
        text = getattr(obj, "instruction", None) if obj is not None else None
        if isinstance(text, str) and text:
            return text
        if isinstance(text, dict) and text.get("instruction_text"):
            return str(text["instruction_text"])
    return ""


def _finite_action(a: TaskAction) -> TaskAction:
    if a.is_finite():
        return a
    return TaskAction(*(v if math.isfinite(v) else 0.0 for v in a.velocity), a.behavior)


def episode_stem(episode_id: str) -> str:
    """An episode id as a file or folder name (traces, per-episode pages, rollout folders)."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(episode_id)) or "episode"


def _stable_seed(text: str) -> int:
    import hashlib

    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little") & ((1 << 63) - 1)


# --------------------------------------------------------------------------------------
# Running a checkpoint through the runner
# --------------------------------------------------------------------------------------


def make_render_env(robot: str, image_size: int):
    """The suites' env with rendering on (the runner's ``make_env`` renders nothing: its
    baselines read no pixels, a trained policy does)."""
    from ..tasks.suites import make_env

    return make_env(robot, image_size, render=True)


def run_checkpoint(
    checkpoint: str | os.PathLike,
    *,
    suite: str = "r2r",
    split: str = "val_unseen",
    out: str | os.PathLike = "runs/eval-checkpoint",
    episodes: int | Sequence[Any] | None = None,
    action_interface: str = "decoder",
    workers: int = 1,
    seed: int = 0,
    max_steps: int | None = None,
    image_size: int | None = None,
    trace: bool = True,
    save_frames: bool = True,
    progress: bool = False,
    dtw: str = "fast",
    batch: int = 16,
    data: str | None = None,
    executor: Any = None,
    refill: bool = True,
    **options: Any,
) -> dict[str, Any]:
    """Evaluate a checkpoint closed-loop; ``episodes`` is a count or a list of ``EvalEpisode``.

    ``eval.runner.run`` with the ``checkpoint`` policy on rendering envs: it writes what
    ``run_suite`` writes (``config.json``, ``episodes.jsonl``, ``gt.json.gz``,
    ``metrics.json``; resumable, seeded, ``workers`` processes or a Ray cluster with
    ``executor``) plus ``traces/``. Episodes are played ``batch`` at a time in lockstep
    (``runner.play_batch``; ``refill``: ``RunConfig.refill``), scored by the suites'
    ``score_episode`` unchanged."""
    from .runner import RunConfig, run

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if options.get("stop_confirmations") is not None:  # a bad count fails here, before any env is built
        check_stop_confirmations(options["stop_confirmations"])
    if options.get("turn_commitment") is not None:
        check_turn_commitment(options["turn_commitment"])
    if image_size is None:
        from ..model.checkpoint import read_policy_config

        image_size = int(read_policy_config(checkpoint).model.image_size)
    out = Path(out)
    opts: dict[str, Any] = {"checkpoint": str(checkpoint), "action_interface": action_interface, **options}
    if trace:
        opts.update(trace_dir=str(out / "traces"), save_frames=save_frames)
    if workers > 1:
        opts.setdefault("threads", max(1, (os.cpu_count() or 1) // workers))
    cfg = RunConfig(
        policy="checkpoint", suite=suite, split=split, episodes=episodes if isinstance(episodes, int) else None,
        out=str(out), workers=workers, seed=seed, dtw=dtw, max_steps=max_steps, policy_options=opts, image_size=image_size,
        data=data, render=True, batch_envs=max(1, int(batch)), refill=refill,
    )
    eps = None if episodes is None or isinstance(episodes, int) else list(episodes)
    return run(cfg, eps, progress=progress, executor=executor, extra_metrics={"action_interface": action_interface})


def read_traces(trace_dir: str | os.PathLike) -> dict[str, list[dict[str, Any]]]:
    """``{episode_file_stem: [step rows]}`` of a run's ``traces/`` folder."""
    d = Path(trace_dir)
    out: dict[str, list[dict[str, Any]]] = {}
    if not d.exists():
        return out
    for f in sorted(d.glob("*.jsonl")):
        rows = []
        for line in f.read_text(encoding="utf-8").splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a torn last line
        out[f.stem] = rows
    return out


__all__ = ["CheckpointPolicy", "load_checkpoint_policy", "run_checkpoint", "history_entry", "nav_text", "known_pose", "pose_list", "read_traces", "episode_instruction"]
