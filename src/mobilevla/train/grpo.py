"""Offline GRPO (the paper's "GRPO-Based Reasoning-to-Action Optimization") and its baselines.

Each step: take ``inputs_per_update`` step records (5), sample N = 8 candidates for each in one
batched generation, let the frozen decoder turn every candidate's reasoning states into an
action, score R_mov / R_beh / R_fmt (weights 1.0 / 1.0 / 0.2), form group-relative
advantages, and maximise the clipped surrogate minus beta * k3 KL to a frozen copy of the
starting policy, with per-sequence 1/L_j averaging. ``epochs_per_batch`` > 1 repeats the
update on the same rollout, so that the ratio leaves 1 and clipping can act (in the authors'
code it never does). The decoder is frozen (policy stage ``grpo``).

``objective``: ``grpo`` | ``ppo`` (value head + GAE, ``ppo.py``) | ``reward_sft`` (greedy,
reward-weighted CE, ``reward_sft.py``); the same loop, data, rewards and logging, each
objective a row of ``OBJECTIVE_TABLE`` (its update and what it needs).

``mode``: ``offline`` (the above) | ``closed_loop`` (``closed_loop.py``: each group is N
rollouts in the simulator from one training episode's start, with episode-level rewards; the
same update, checkpoints, resume and logs). The candidates are re-scored as ``scoring.py``
describes (``grpo.scoring``); ``grpo_curves.png`` (``curves.py``) is written beside
``log.jsonl`` at the end of a run.
"""

from __future__ import annotations

import copy
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import torch

from .data import EncodedDataset, load_stage_records
from .grpo_math import GroupStats, advantage_contributions, group_advantages
from .loop_utils import (
    EpochBatches,
    RunLogger,
    build_optimizer,
    build_scheduler,
    iterate_forever,
    next_position,
    progress_bar,
    ensure_final_free,
    save_final,
    latest_checkpoint,
    load_train_state,
    save_checkpoint,
)
from .rewards import RewardConfig
from .rollout import Rollout, make_rollout, scoring_batch
from .scoring import PG_TOKENS, Sequences, grpo_update
from .sft import load_policy, make_accelerator

MODES = ("offline", "closed_loop")
SCALE_REWARDS = ("group", "none")  # grpo.scale_rewards


@dataclass(frozen=True)
class Objective:
    """One row of the objective table: how its rollouts are drawn and how it updates.

    ``update(model, ref, value_head, rollout, seqs, advantages, gcfg, optimizer, acc, params)``
    returns the update's logged statistics (``rollout`` is None in closed loop)."""

    update: Callable[..., dict[str, Any]]
    sample: bool = True  # N sampled candidates per input (False: one greedy output)
    reference: bool = True  # a frozen pi_ref for the KL term (when beta != 0)
    value_head: bool = False
    closed_loop: bool = False  # may run with grpo.mode=closed_loop


def _grpo(model, ref, value_head, rollout, seqs, adv, g, optimizer, acc, params):
    return grpo_update(model, ref, seqs, adv, g, optimizer, acc, params)


def _teacher_forcing(model, rollout):
    proc = getattr(model, "module", model).processor
    return scoring_batch(proc, rollout.examples, rollout.completion_ids, rollout.completion_mask, rollout.reasoning_mask)


def _ppo(model, ref, value_head, rollout, seqs, adv, g, optimizer, acc, params):
    from .ppo import ppo_update

    batch, positions = _teacher_forcing(model, rollout)
    return ppo_update(model, ref, value_head, rollout, batch, positions, g, optimizer, acc, params)


def _reward_sft(model, ref, value_head, rollout, seqs, adv, g, optimizer, acc, params):
    from .reward_sft import reward_sft_update

    batch, positions = _teacher_forcing(model, rollout)
    return reward_sft_update(model, rollout, batch, positions, g, optimizer, acc, params)


OBJECTIVE_TABLE = {
    "grpo": Objective(_grpo, closed_loop=True),
    "ppo": Objective(_ppo, value_head=True),
    "reward_sft": Objective(_reward_sft, sample=False, reference=False),
}
OBJECTIVES = tuple(OBJECTIVE_TABLE)


@dataclass
class GRPOResult:
    out_dir: Path
    final: Path | None
    steps: int
    history: list[dict[str, Any]] = field(default_factory=list)
    policy: Any = None


def reward_config(gcfg) -> RewardConfig:
    return RewardConfig(
        use_mov=gcfg.use_mov, use_beh=gcfg.use_beh, use_fmt=gcfg.use_fmt, use_goal=gcfg.use_goal,
        lambda_mov=gcfg.lambda_mov, lambda_beh=gcfg.lambda_beh, lambda_fmt=gcfg.lambda_fmt, lambda_goal=gcfg.lambda_goal,
        s_v=gcfg.s_v, s_omega=gcfg.s_omega,
    )


def frozen_reference(policy):
    """A frozen copy of the starting policy (pi_ref), never updated."""
    ref = copy.deepcopy(policy)
    ref.set_stage("inference")
    ref.eval()
    return ref


def reward_stats(per_func: torch.Tensor, rewards: torch.Tensor, names: Sequence[str], weights: Sequence[float],
                 num_generations: int, adv: torch.Tensor, frac_zero_std: float) -> dict[str, Any]:
    """The logged reward and advantage statistics of one update. per_func: (R, K) reward terms
    of the R scored candidates (NaN = unscorable), rewards: (R,), adv: (R,)."""
    ok = ~torch.isnan(rewards)
    rw = rewards[ok]
    s: dict[str, Any] = {
        "reward": float(rw.mean()) if rw.numel() else float("nan"),
        "reward_std": float(rw.std()) if rw.numel() > 1 else 0.0,
        "unscorable": int((~ok).sum()),
        "adv_mean": float(adv.mean()), "adv_std": float(adv.std()) if adv.numel() > 1 else 0.0,
        "adv_min": float(adv.min()), "adv_max": float(adv.max()), "adv_abs_mean": float(adv.abs().mean()),
        "frac_zero_std_groups": frac_zero_std,
    }
    for k, name in enumerate(names):
        col = per_func[:, k]
        col = col[~torch.isnan(col)]
        s[f"reward_{name}"] = float(col.mean()) if col.numel() else float("nan")
    if num_generations > 1:
        contrib = advantage_contributions(per_func, weights, num_generations)
        for k, name in enumerate(names):
            s[f"adv_contrib_{name}"] = float(contrib[k])
    return s


def group_std_stats(std: torch.Tensor | None) -> dict[str, float]:
    """Median, smallest and largest within-group reward std of one update (std: (B,), NaN =
    fewer than two scorable candidates), and the share of groups below 0.05. Empty if none."""
    if std is None:
        return {}
    ok = std[~torch.isnan(std)]
    if not ok.numel():
        return {}
    return {"group_std_median": float(ok.median()), "group_std_min": float(ok.min()), "group_std_max": float(ok.max()),
            "frac_group_std_below_0.05": float((ok < 0.05).float().mean())}


def _rollout_stats(r: Rollout, adv: torch.Tensor, gstats: GroupStats | None) -> dict[str, Any]:
    s = reward_stats(r.per_func, r.rewards, r.reward_names, r.weights, r.num_generations, adv, gstats.frac_zero_std if gstats else 0.0)
    s.update(group_std_stats(gstats.std if gstats else None))
    s["completion_len"] = float(r.completion_mask.float().sum(-1).mean())
    return s


def closed_loop_stats(col) -> dict[str, Any]:
    """The logged statistics of one closed-loop update (``closed_loop.ClosedLoopBatch``)."""
    s = reward_stats(col.per_func, col.rewards, col.names, col.weights, col.num_generations, col.advantages, col.frac_zero_std)
    s.update(group_std_stats(col.group_std))
    m = col.sequences.completion_mask
    s.update(completion_len=float(m.float().sum(-1).mean()) if len(m) else 0.0, decisions=len(col.sequences),
             episode_steps=sum(col.steps) / len(col.steps), play_s=col.timing_s["play"])
    if col.expert_steps:  # the expert's steps before the handover (grpo.closed_loop.handover_m; 0 without it)
        s["expert_steps"] = sum(col.expert_steps) / len(col.expert_steps)
    s["start_episodes"] = col.episode_ids[:: col.num_generations]  # the update's start states, one per group
    return s


def train_grpo(
    cfg,
    data: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    init: str | os.PathLike | None = None,
    resume: str | os.PathLike | None = None,
    root: str | os.PathLike | None = None,
    stop_at_step: int | None = None,
    policy=None,
    write_final: bool = True,
) -> GRPOResult:
    """Run offline GRPO (or the PPO / reward-SFT baseline, ``cfg.grpo.objective``), or
    closed-loop GRPO in the simulator (``cfg.grpo.mode == "closed_loop"``: ``data`` unused).

    The starting policy is ``init`` (normally the stage-2 SFT checkpoint) or ``policy``;
    ``resume`` (a checkpoint dir or ``"auto"``) continues a run exactly.
    """
    from ..configuration import save_config

    g = cfg.grpo
    if g.objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {g.objective!r}; expected one of {list(OBJECTIVES)}")
    obj = OBJECTIVE_TABLE[g.objective]
    if g.num_generations < 2 and g.objective == "grpo":
        raise ValueError("GRPO needs num_generations >= 2 (a group baseline)")
    if g.mode not in MODES:
        raise ValueError(f"unknown grpo.mode {g.mode!r}; expected one of {list(MODES)}")
    closed = g.mode == "closed_loop"
    if g.decoder_anchor < 0 or (g.decoder_anchor > 0 and g.objective != "grpo"):
        raise ValueError(f"grpo.decoder_anchor={g.decoder_anchor} applies to objective grpo with a weight >= 0, not {g.objective!r}")
    if g.pg_tokens not in PG_TOKENS or (g.pg_tokens != "all" and g.objective != "grpo"):
        raise ValueError(f"grpo.pg_tokens={g.pg_tokens!r}: expected one of {list(PG_TOKENS)}, and 'all' unless objective is grpo")
    if g.scale_rewards not in SCALE_REWARDS:
        raise ValueError(f"unknown grpo.scale_rewards {g.scale_rewards!r}; expected one of {list(SCALE_REWARDS)}")
    if closed and g.use_goal:
        raise ValueError("grpo.use_goal scores a candidate against its record's reference rationale: offline mode only, not closed_loop")
    if closed and not obj.closed_loop:
        raise ValueError(f"grpo.mode=closed_loop trains with objective grpo, not {g.objective!r}")
    out_dir = Path(out_dir)
    ckpt_root = out_dir / "checkpoints"
    acc = make_accelerator(g.bf16)
    main = acc.is_main_process
    if write_final and main:
        ensure_final_free(out_dir)
    records = None if closed else load_stage_records(data, "grpo", root=root)
    if resume == "auto":
        resume = latest_checkpoint(ckpt_root)
    if resume:
        # pi_ref is the run's starting policy, stored with the run on its first checkpoint.
        ref_dir = out_dir / "reference"
        policy = load_policy(cfg, resume, None)
        ref = load_policy(cfg, ref_dir, None) if ref_dir.exists() else None
        if ref is None and obj.reference and (g.beta != 0.0 or g.decoder_anchor > 0):
            raise FileNotFoundError(f"cannot resume {resume}: the frozen reference {ref_dir} is missing")
    else:
        if policy is None:
            if init is None:
                raise ValueError("GRPO starts from a trained policy: give --init CKPT (the stage-2 SFT checkpoint)")
            policy = load_policy(cfg, init, None)
        ref = None
    policy.set_stage("grpo", train_perception=g.train_perception)
    policy.train()
    policy.to(acc.device)
    if ref is None and obj.reference and (g.beta != 0.0 or g.decoder_anchor > 0):
        ref = frozen_reference(policy)
        if main:
            out_dir.mkdir(parents=True, exist_ok=True)
            if not (out_dir / "reference").exists():
                ref.save_pretrained(out_dir / "reference", metadata={"role": "grpo reference policy"})
    if ref is not None:
        ref.set_stage("inference")
        ref.eval()
        ref.to(acc.device)

    if closed:
        from .closed_loop import ClosedLoopGroups

        source = ClosedLoopGroups(g, policy.cfg.model.image_size)  # start states and their envs
    else:
        source = EncodedDataset(records, policy.processor, with_target=False)
    batches = EpochBatches(len(source), g.inputs_per_update, cfg.seed, rank=acc.process_index, world=acc.num_processes)
    value_head = None
    params = [p for p in policy.parameters() if p.requires_grad]
    optimizer = build_optimizer(policy.named_parameters(), g.lr, g.weight_decay)
    if obj.value_head:
        from .ppo import ValueHead

        value_head = ValueHead(policy.hidden_size).to(acc.device)
        optimizer.add_param_group({"params": list(value_head.parameters()), "lr": g.value_lr, "weight_decay": 0.0})
        params = params + list(value_head.parameters())
    scheduler = build_scheduler(optimizer, g.steps, g.warmup_ratio, g.scheduler)
    sampler = torch.Generator().manual_seed(cfg.seed + 1)
    modules = {"value_head": value_head} if value_head is not None else {}
    step, epoch, index = 0, 0, 0
    if resume:
        pos = load_train_state(resume, optimizer, scheduler, generators={"sample": sampler}, modules=modules)
        step, epoch, index = pos["step"], pos["epoch"], pos["index"]
    model, optimizer = acc.prepare(policy, optimizer)
    base_optimizer = getattr(optimizer, "optimizer", optimizer)
    rcfg = reward_config(g)
    N = g.num_generations if obj.sample else 1

    logger = RunLogger(out_dir, tensorboard=g.tensorboard, enabled=main, start_step=step)
    if main:
        save_config(cfg, out_dir / f"config.{g.objective}.yaml")
    history: list[dict[str, Any]] = []
    stream = iterate_forever(batches.epoch, epoch, index)
    bar = progress_bar(main and g.progress, g.steps, step, g.objective)
    try:
        while step < g.steps:
            t0 = time.perf_counter()
            ep, idx, b_idx = next(stream)
            unwrapped = acc.unwrap_model(model)
            if closed:
                col = source.collect(unwrapped, b_idx, sampler, rcfg)
                seqs, adv = col.sequences, col.row_advantages
                row = closed_loop_stats(col)
            else:
                rollout = make_rollout(
                    unwrapped, [source[i] for i in b_idx], rcfg, N, sample=obj.sample, temperature=g.temperature, top_p=g.top_p,
                    max_new_tokens=g.max_new_tokens, generator=sampler, batched=g.batched_sampling, action_source=g.action_source,
                )
                adv, gstats = group_advantages(rollout.rewards, N, g.adv_eps, scale=g.scale_rewards == "group") if N > 1 else (torch.zeros(len(rollout.texts)), None)
                seqs = Sequences(rollout.examples, rollout.completion_ids, rollout.completion_mask, rollout.reasoning_mask, group_size=N)
                row = _rollout_stats(rollout, adv, gstats)
            t1 = time.perf_counter()
            lr = base_optimizer.param_groups[0]["lr"]
            ustats = obj.update(model, ref, value_head, None if closed else rollout, seqs, adv, g, optimizer, acc, params)
            scheduler.step()
            step += 1
            epoch, index = next_position(batches, ep, idx)
            t2 = time.perf_counter()
            row.update(ustats)
            row.update(lr=lr, rollout_s=t1 - t0, update_s=t2 - t1, well_formed=row.get("reward_fmt", float("nan")))
            history.append({"step": step, **row})
            if step % g.log_every == 0 or step == g.steps:
                logger.log(step, row, prefix=g.objective)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(reward=f"{row['reward']:.3f}", kl=f"{row.get('kl', 0.0):.4f}")
            stopping = stop_at_step is not None and step >= stop_at_step
            if (g.save_every and step % g.save_every == 0) or stopping or step == g.steps:
                acc.wait_for_everyone()
                if main:
                    save_checkpoint(
                        ckpt_root, step, acc.unwrap_model(model), base_optimizer, scheduler,
                        {"epoch": epoch, "index": index, "objective": g.objective},
                        generators={"sample": sampler}, modules=modules,
                        metadata={"trainer": g.objective, "step": step}, keep_last=g.keep_last,
                    )
            if stopping:
                break
    finally:
        if bar is not None:
            bar.close()
        logger.close()
        if closed:
            source.close()
    policy = acc.unwrap_model(model)
    if main and g.curves and logger.path.exists():
        from .curves import plot_grpo_curves

        plot_grpo_curves(logger.path)  # grpo_curves.png beside log.jsonl
    final = None
    if write_final and step >= g.steps and main:
        final = save_final(out_dir, policy, {"trainer": g.objective, "step": step})
    return GRPOResult(out_dir=out_dir, final=final, steps=step, history=history, policy=policy)


__all__ = ["OBJECTIVES", "OBJECTIVE_TABLE", "Objective", "GRPOResult", "train_grpo", "grpo_update", "frozen_reference", "reward_config"]
