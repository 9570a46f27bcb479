"""PPO pieces for the paper's PPO-vs-GRPO ablation: token rewards, GAE, value loss.

PPO replaces GRPO's group baseline by a learned value V(c_l) per completion token (a value
head on the policy's hidden states). Everything else is matched to GRPO, as the ablation
asks: the same sequence reward r_j (given at the last completion token), the same clipped
surrogate, the same k3 KL penalty in the loss (beta), and the same 1/L_j averaging.

Shapes: M sequences, T padded completion tokens, mask (M, T) with 1 on valid tokens
(valid tokens are a prefix of each row).
"""

from __future__ import annotations

import torch

from .grpo_math import grpo_loss, masked_token_mean, sequence_mean


def terminal_rewards(rewards: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Place each sequence's reward on its last valid token. rewards: (M,) (NaN -> 0); mask: (M, T)."""
    m = mask.to(torch.float32)
    last = (m.sum(-1).long() - 1).clamp(min=0)  # (M,)
    out = torch.zeros_like(m)
    r = torch.nan_to_num(rewards.to(torch.float32), nan=0.0)
    out[torch.arange(m.shape[0]), last] = r * (m.sum(-1) > 0)
    return out


def gae(
    token_rewards: torch.Tensor, values: torch.Tensor, mask: torch.Tensor, gamma: float = 1.0, lam: float = 0.95
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation over completion tokens.

    delta_l = r_l + gamma V_{l+1} - V_l (V after the last valid token is 0);
    A_l = delta_l + gamma lam A_{l+1}; returns (advantages, returns = A + V), both (M, T), 0 on padding.
    """
    m = mask.to(values.dtype)
    v = values * m
    T = v.shape[1]
    adv = torch.zeros_like(v)
    last = torch.zeros_like(v[:, 0])
    for t in reversed(range(T)):
        next_v = v[:, t + 1] if t + 1 < T else torch.zeros_like(last)
        delta = token_rewards[:, t] + gamma * next_v - v[:, t]
        last = (delta + gamma * lam * last) * m[:, t]
        adv[:, t] = last
    return adv, (adv + v) * m


def whiten(x: torch.Tensor, mask: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(x - mean) / std over the valid tokens of the batch; 0 on padding. x, mask: (M, T)."""
    m = mask.to(x.dtype)
    mean = masked_token_mean(x, m)
    var = masked_token_mean((x - mean) ** 2, m)
    return (x - mean) / torch.sqrt(var + eps) * m


def value_loss(
    values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor, mask: torch.Tensor, clip: float = 0.2
) -> torch.Tensor:
    """Clipped value loss 0.5 * max((V - R)^2, (clip(V, V_old +- c) - R)^2), per-sequence averaged."""
    v_clipped = old_values + torch.clamp(values - old_values, -clip, clip)
    per_token = 0.5 * torch.max((values - returns) ** 2, (v_clipped - returns) ** 2)
    return sequence_mean(per_token, mask)


def ppo_loss(
    logp: torch.Tensor,
    old_logp: torch.Tensor,
    ref_logp: torch.Tensor | None,
    advantages: torch.Tensor,
    values: torch.Tensor,
    old_values: torch.Tensor,
    returns: torch.Tensor,
    mask: torch.Tensor,
    *,
    clip_eps: float = 0.2,
    beta: float = 0.04,
    vf_coef: float = 0.5,
    value_clip: float = 0.2,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Policy (clipped surrogate with token advantages) + beta * k3 KL + vf_coef * value loss. All (M, T).

    The policy term is ``grpo_loss`` itself with token-level advantages (same clipping, KL and
    1/L_j averaging); only the baseline (a value head) differs."""
    pg, stats = grpo_loss(logp, old_logp, ref_logp, advantages, mask, clip_eps=clip_eps, beta=beta)
    vl = value_loss(values, old_values, returns, mask, value_clip)
    stats.update(policy_loss=float(pg.detach()), value_loss=float(vl.detach()))
    return pg + vf_coef * vl, stats


__all__ = ["terminal_rewards", "gae", "whiten", "value_loss", "ppo_loss"]
