"""Reward-weighted cross-entropy (the paper's "Reward-SFT" row: reward, no sampling).

Each input gets one deterministic (greedy) output from the current policy, scored with the
GRPO rewards; the loss is the per-sequence token NLL of those outputs weighted by
w = M * softmax(r / tau) over the batch (so weights average to 1; unscorable -> 0):

    L = 1/M sum_j w_j * (1/L_j sum_l -log p(y_jl | c_jl))

Weights are constants (no gradient flows through the reward).
"""

from __future__ import annotations

import torch


def reward_weights(rewards: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """w = M' * softmax(r / tau) over the scorable entries (M' of them); NaN rewards get 0. (M,) -> (M,)."""
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    ok = ~torch.isnan(rewards)
    w = torch.zeros_like(rewards, dtype=torch.float32)
    if ok.any():
        z = rewards[ok].float() / temperature
        w[ok] = torch.softmax(z, dim=0) * ok.sum()
    return w


def reward_weighted_nll(token_logp: torch.Tensor, mask: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """1/M sum_j w_j * mean_l(-logp_jl). token_logp, mask: (M, T); weights: (M,) (detached)."""
    m = mask.to(token_logp.dtype)
    per_seq = -(token_logp * m).sum(-1) / m.sum(-1).clamp(min=1.0)  # (M,)
    return (weights.detach().to(per_seq.dtype) * per_seq).mean()


__all__ = ["reward_weights", "reward_weighted_nll"]
