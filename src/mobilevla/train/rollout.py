"""Rollouts for offline GRPO and its baselines: N candidates per input, their actions, rewards.

Batched sampling (the default): the B inputs' prompts are collated once, each prompt's
observations encoded and its prefill run once, the KV cache repeated N times, and all B*N
candidates come out of one KV-cache generation (``shared_prefill=False``: the prompts are
repeated N times before encoding and prefill instead; same candidates, slower). Sequential sampling
(``batched=False``) generates them one after another, as the authors' code does; it exists
for the speed benchmark and gives candidates from the same distribution.

Each candidate's action comes from the frozen decoder on its reasoning states
(``action_source="decoder"``, the paper) or from parsing its answer text (``"parsing"``, the
deterministic interface of the reward ablations).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import torch
import torch.nn.functional as F

from ..schema import FormatError, parse_output
from .grpo_math import combine_rewards, rewards_to_tensor
from .losses import IGNORE_INDEX
from .rewards import RewardConfig, goal_claim, score


@dataclass
class Rollout:
    """B inputs x N candidates, rows grouped by input (row = b * N + j)."""

    examples: list[dict[str, Any]]  # (B*N) prompt examples (the processor's encode output, no target)
    completion_ids: torch.Tensor  # (M, T) generated ids, pad after the stop
    completion_mask: torch.Tensor  # (M, T) bool
    reasoning_mask: torch.Tensor  # (M, T) bool
    gen_logprobs: torch.Tensor  # (M, T) sampling-time log-probs (temperature 1)
    hidden: torch.Tensor  # (M, T, d) last-layer states of the generated tokens (no grad)
    texts: list[str]
    pred_velocity: list[tuple[float, float, float] | None]
    pred_behavior: list[str | None]
    target_velocity: list[tuple[float, float, float] | None]
    target_behavior: list[str | None]
    reward_names: list[str]
    per_func: torch.Tensor  # (M, K) rewards per term, NaN = unscorable
    rewards: torch.Tensor  # (M,) weighted sum, NaN = unscorable
    weights: list[float]
    num_generations: int
    timing_ms: dict[str, float] = field(default_factory=dict)


def _repeat(batch: dict[str, torch.Tensor], n: int) -> dict[str, torch.Tensor]:
    return {k: v.repeat_interleave(n, dim=0) if torch.is_tensor(v) else v for k, v in batch.items()}


def _actions_from_text(texts: Sequence[str], vocab, nav_period_s: float):
    from ..model import parse_action

    vels, behs = [], []
    for t in texts:
        try:
            _, answer = parse_output(t)
        except FormatError:
            vels.append(None)
            behs.append(None)
            continue
        pa = parse_action(answer, vocab, nav_period_s)
        vels.append(tuple(pa.action.velocity) if pa.ok else None)
        behs.append(pa.action.behavior if pa.ok else None)
    return vels, behs


def _pad_cat(parts: list[torch.Tensor], value) -> torch.Tensor:
    """Concatenate (B_i, T_i[, d]) tensors along rows, right-padding T to the longest."""
    T = max(p.shape[1] for p in parts)
    padded = []
    for p in parts:
        widths = (0, T - p.shape[1]) if p.dim() == 2 else (0, 0, 0, T - p.shape[1])
        padded.append(F.pad(p.to(torch.float32) if p.dtype == torch.bool else p, widths, value=float(value)).to(p.dtype))
    return torch.cat(padded, 0)


@torch.no_grad()
def generate_candidates(
    policy,
    examples: Sequence[dict[str, Any]],
    num_generations: int,
    *,
    sample: bool = True,
    temperature: float = 1.0,
    top_p: float = 1.0,
    max_new_tokens: int = 64,
    generator: torch.Generator | None = None,
    batched: bool = True,
    action_source: str = "decoder",
    shared_prefill: bool = True,
):
    """Generate N candidates per example and their actions. Returns (g-like dict, velocities, behaviors).

    ``batched`` and ``shared_prefill`` (the default): each input's observations are encoded
    and its prompt prefilled once, and the KV cache is repeated N times before decoding;
    ``shared_prefill=False`` repeats the prompt N times first (the same candidates, N-fold
    encode + prefill); ``batched=False``: one candidate at a time, as the authors' code does."""
    proc = policy.processor
    N = num_generations
    was_training = policy.training
    policy.eval()
    try:
        if batched and shared_prefill:
            # the N candidates of one input share its prompt: encode + prefill it once, then
            # continue N rows from the repeated cache (same rows, same order as _repeat)
            batch = proc.collate(list(examples), padding_side="left")
            outs = [policy.generate(batch, max_new_tokens=max_new_tokens, sample=sample, temperature=temperature, top_p=top_p, generator=generator, num_repeats=N, goal_claim_min_prob=0.0)]
        elif batched:
            batch = _repeat(proc.collate(list(examples), padding_side="left"), N)
            outs = [policy.generate(batch, max_new_tokens=max_new_tokens, sample=sample, temperature=temperature, top_p=top_p, generator=generator, goal_claim_min_prob=0.0)]
        else:  # one candidate at a time, as the authors' code does
            outs = []
            for ex in examples:
                one = proc.collate([ex], padding_side="left")
                for _ in range(N):
                    outs.append(policy.generate(one, max_new_tokens=max_new_tokens, sample=sample, temperature=temperature, top_p=top_p, generator=generator, goal_claim_min_prob=0.0))
        if action_source == "decoder":
            decs = [policy.decode_actions(g) for g in outs]
            vel = torch.cat([d.velocity.float() for d in decs]).cpu()
            beh = torch.cat([d.behavior_logits.float() for d in decs]).argmax(-1).cpu()
            texts = [t for g in outs for t in g.texts]
            pred_v = [tuple(float(x) for x in v) for v in vel]
            pred_b = [policy.vocab.name(int(k)) for k in beh]
        elif action_source == "parsing":
            texts = [t for g in outs for t in g.texts]
            pred_v, pred_b = _actions_from_text(texts, policy.vocab, policy.cfg.model.nav_period_s)
        else:
            raise ValueError(f"action_source must be 'decoder' or 'parsing', got {action_source!r}")
    finally:
        policy.train(was_training)
    pad = policy.processor.pad_id
    gen = {
        "sequences": _pad_cat([g.sequences for g in outs], pad).cpu(),
        "token_mask": _pad_cat([g.token_mask for g in outs], False).cpu(),
        "reasoning_mask": _pad_cat([g.reasoning_mask for g in outs], False).cpu(),
        "token_logprobs": _pad_cat([g.token_logprobs for g in outs], 0.0).cpu(),
        "hidden": _pad_cat([g.hidden for g in outs], 0.0).cpu(),
        "texts": texts,
        "timing_ms": {k: sum(g.timing_ms.get(k, 0.0) for g in outs) for k in outs[0].timing_ms},
    }
    return gen, pred_v, pred_b


def make_rollout(
    policy,
    examples: Sequence[dict[str, Any]],
    reward_cfg: RewardConfig,
    num_generations: int,
    **gen_kwargs: Any,
) -> Rollout:
    """Sample, decode actions, and score. ``examples``: B prompt examples with action targets."""
    import time

    t0 = time.perf_counter()
    gen, pred_v, pred_b = generate_candidates(policy, examples, num_generations, **gen_kwargs)
    t1 = time.perf_counter()
    N = num_generations
    rep = [ex for ex in examples for _ in range(N)]
    vocab = policy.vocab
    tv = [tuple(float(x) for x in ex["velocity"]) if float(ex["loc_mask"]) > 0 else None for ex in rep]
    tb = [vocab.name(int(ex["behavior"])) if float(ex["beh_mask"]) > 0 else None for ex in rep]
    # R_goal's targets: each input's own reference rationale (EncodedDataset), read once per input
    tg = [c for ex in examples for c in [goal_claim(ex.get("reference_output"))] * N] if reward_cfg.use_goal else [None] * len(rep)
    names, cols, weights = score(gen["texts"], reward_cfg, pred_velocity=pred_v, target_velocity=tv, pred_behavior=pred_b, target_behavior=tb,
                                 target_goal_claim=tg)
    per_func = rewards_to_tensor(cols)
    rewards = combine_rewards(per_func, weights)
    t2 = time.perf_counter()
    return Rollout(
        examples=rep, completion_ids=gen["sequences"], completion_mask=gen["token_mask"], reasoning_mask=gen["reasoning_mask"],
        gen_logprobs=gen["token_logprobs"], hidden=gen["hidden"], texts=gen["texts"], pred_velocity=pred_v, pred_behavior=pred_b,
        target_velocity=tv, target_behavior=tb, reward_names=names, per_func=per_func, rewards=rewards, weights=list(weights),
        num_generations=N, timing_ms={**gen["timing_ms"], "sample_total": (t1 - t0) * 1e3, "score": (t2 - t1) * 1e3},
    )


def scoring_batch(processor, rollout_examples: Sequence[dict[str, Any]], completion_ids: torch.Tensor, completion_mask: torch.Tensor, reasoning_mask: torch.Tensor):
    """Prompt + completion as a right-padded teacher-forcing batch (labels = completion tokens).

    Returns (batch, positions): positions (M, T) long, the column of completion token l of row j
    in the batch (its label position); use with ``gather_completion``.
    """
    exs, starts = [], []
    for j, ex in enumerate(rollout_examples):
        m = completion_mask[j].bool()
        comp = completion_ids[j][m]  # (n_j,)
        n = comp.shape[0]
        p = ex["input_ids"].shape[0]
        new = dict(ex)
        new["input_ids"] = torch.cat([ex["input_ids"], comp])
        new["labels"] = torch.cat([torch.full((p,), IGNORE_INDEX, dtype=torch.long), comp])
        new["token_type"] = torch.cat([ex["token_type"], torch.zeros(n, dtype=ex["token_type"].dtype)])
        new["reasoning_mask"] = torch.cat([torch.zeros(p, dtype=torch.bool), reasoning_mask[j][m].bool()])
        exs.append(new)
        starts.append(p)
    batch = processor.collate(exs, padding_side="right")
    T = completion_ids.shape[1]
    L = batch["input_ids"].shape[1]
    pos = torch.tensor(starts).unsqueeze(1) + torch.arange(T).unsqueeze(0)  # (M, T)
    return batch, pos.clamp(max=L - 1)


def gather_completion(per_position: torch.Tensor, positions: torch.Tensor, completion_mask: torch.Tensor) -> torch.Tensor:
    """(M, L[, d]) values at batch positions -> (M, T[, d]) per completion token, 0 where invalid."""
    pos = positions.to(per_position.device)
    m = completion_mask.to(per_position.device)
    if per_position.dim() == 2:
        return per_position.gather(1, pos) * m.to(per_position.dtype)
    out = per_position.gather(1, pos.unsqueeze(-1).expand(-1, -1, per_position.shape[-1]))
    return out * m.unsqueeze(-1).to(out.dtype)


__all__ = ["Rollout", "generate_candidates", "make_rollout", "scoring_batch", "gather_completion"]


def evaluate_rewards(policy, examples: Sequence[dict[str, Any]], reward_cfg: RewardConfig, num_generations: int = 8, *, seed: int = 0, chunk: int = 8, **gen_kwargs: Any) -> dict[str, float]:
    """Mean reward (and per term) of N sampled candidates per example, with a fixed sampling seed."""
    gen = torch.Generator().manual_seed(seed)
    per, tot = [], []
    names: list[str] = []
    for i in range(0, len(examples), chunk):
        r = make_rollout(policy, list(examples[i : i + chunk]), reward_cfg, num_generations, generator=gen, **gen_kwargs)
        per.append(r.per_func)
        tot.append(r.rewards)
        names = r.reward_names
    pf, rw = torch.cat(per), torch.cat(tot)
    out = {"reward": float(torch.nanmean(rw))}
    for k, n in enumerate(names):
        out[f"reward_{n}"] = float(torch.nanmean(pf[:, k]))
    return out
