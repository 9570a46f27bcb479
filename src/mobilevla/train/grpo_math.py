"""GRPO as small pure functions of tensors (the paper's J_GRPO; TRL's pieces, reference.md s.6).

Shapes: M = B * N candidate sequences (B inputs, N = num_generations, grouped contiguously:
candidates of input b are rows b*N .. b*N+N-1), T = padded completion length, K = reward terms.

    r_j        = sum_k lambda_k R_k(o_j)                     (NaN terms skipped; all-NaN -> unscorable)
    A_j        = (r_j - mean_group) / (std_group + eps)      (unscorable -> A_j = 0)
    rho_jl     = exp(logp_jl - logp_old_jl)
    s_jl       = min(rho_jl A_j, clip(rho_jl, 1-eps_c, 1+eps_c) A_j)
    kl_jl      = exp(ref_jl - logp_jl) - (ref_jl - logp_jl) - 1          (k3 estimator, >= 0)
    J          = 1/M sum_j 1/L_j sum_l (s_jl - beta kl_jl);   loss = -J

As in TRL, the group mean and std skip NaN (unscorable) rewards and the std is the unbiased
(Bessel-corrected) one; eps defaults to 1e-4, TRL's value. With equal group sizes,
1/M sum_j equals the paper's E_inputs[1/N sum_j].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch


def selective_log_softmax(logits: torch.Tensor, index: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """log_softmax(logits / temperature) gathered at ``index``.

    logits: (..., V); index: (...) token ids. Returns (...) float32 log-probabilities.
    """
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    lg = logits.float()
    if temperature != 1.0:
        lg = lg / temperature
    picked = torch.gather(lg, -1, index.unsqueeze(-1)).squeeze(-1)  # (...)
    return picked - torch.logsumexp(lg, dim=-1)


def rewards_to_tensor(per_func: Sequence[Sequence[float | None]]) -> torch.Tensor:
    """K lists of M rewards (``None`` = unscorable) -> (M, K) float32 with NaN for None."""
    if not per_func:
        raise ValueError("no reward functions")
    m = len(per_func[0])
    if any(len(col) != m for col in per_func):
        raise ValueError(f"reward functions returned different lengths: {[len(c) for c in per_func]}")
    data = [[float("nan") if v is None else float(v) for v in col] for col in per_func]
    return torch.tensor(data, dtype=torch.float32).T.contiguous().view(m, len(per_func))


def combine_rewards(per_func: torch.Tensor, weights: torch.Tensor | Sequence[float]) -> torch.Tensor:
    """r = sum_k w_k R_k over the non-NaN terms. per_func: (M, K). Returns (M,), NaN where all K are NaN."""
    w = torch.as_tensor(weights, dtype=per_func.dtype, device=per_func.device)  # (K,)
    if w.shape != (per_func.shape[1],):
        raise ValueError(f"{w.numel()} weights for {per_func.shape[1]} reward terms")
    r = (per_func * w.unsqueeze(0)).nansum(dim=1)  # (M,)
    return r.masked_fill(torch.isnan(per_func).all(dim=1), float("nan"))


def nanstd(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Unbiased std over ``dim`` ignoring NaN; NaN where fewer than 2 values (as TRL's ``nanstd``)."""
    mean = torch.nanmean(x, dim=dim, keepdim=True)
    count = (~torch.isnan(x)).sum(dim=dim, keepdim=True).to(x.dtype)
    var = torch.nanmean((x - mean) ** 2, dim=dim, keepdim=True) * count / (count - 1)
    var = torch.where(count > 1, var, torch.full_like(var, float("nan")))
    return var.sqrt().squeeze(dim)


@dataclass
class GroupStats:
    """Per-group reward mean/std (B,) and the fraction of groups whose rewards are all equal."""

    mean: torch.Tensor
    std: torch.Tensor
    frac_zero_std: float


def group_advantages(
    rewards: torch.Tensor, num_generations: int, eps: float = 1e-4, scale: bool = True
) -> tuple[torch.Tensor, GroupStats]:
    """A = (r - mean_group) / (std_group + eps); NaN rewards (unscorable) get A = 0.

    rewards: (M,) with M = B * N. Returns advantages (M,) and per-group statistics.
    A group with fewer than two scorable candidates has no defined std: its advantages are 0.
    """
    if rewards.ndim != 1 or rewards.numel() % num_generations:
        raise ValueError(f"rewards must be (B*N,) with N={num_generations}, got {tuple(rewards.shape)}")
    g = rewards.view(-1, num_generations)  # (B, N)
    mean = torch.nanmean(g, dim=1)  # (B,)
    std = nanstd(g, dim=1)  # (B,)
    adv = g - mean.unsqueeze(1)
    if scale:
        adv = adv / (std.unsqueeze(1) + eps)
    adv = torch.nan_to_num(adv, nan=0.0).view(-1)  # unscorable and single-sample groups -> 0
    zero = torch.isclose(torch.nan_to_num(std, nan=0.0), torch.zeros_like(std))
    return adv, GroupStats(mean=mean, std=std, frac_zero_std=float(zero.float().mean()))


def advantage_contributions(
    per_func: torch.Tensor, weights: Sequence[float], num_generations: int
) -> torch.Tensor:
    """Share of each reward term in the reward-derived advantage (the paper's "Adv. Contrib.").

    The composite advantage is linear in the group-centred weighted terms, so term k's share is
    sum |w_k (R_k - mean_group R_k)| / sum_k' (same), over all candidates. per_func: (M, K).
    Returns (K,) summing to 1 (all zeros when no reward varies inside any group).
    """
    M, K = per_func.shape
    w = torch.as_tensor(weights, dtype=per_func.dtype)
    g = per_func.view(-1, num_generations, K)  # (B, N, K)
    centred = (g - torch.nanmean(g, dim=1, keepdim=True)) * w  # (B, N, K)
    mag = torch.nan_to_num(centred.abs(), nan=0.0).sum(dim=(0, 1))  # (K,)
    total = mag.sum()
    return mag / total if total > 0 else torch.zeros_like(mag)


def clipped_surrogate(
    logp: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor, clip_eps: float = 0.2
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-token min(rho A, clip(rho, 1-eps, 1+eps) A).

    logp, old_logp: (M, T); advantages: (M,) or (M, T). Returns the surrogate (M, T) (to be
    maximised), the ratio rho (M, T), and a bool (M, T) mask of tokens where clipping acted
    (the clipped branch is the smaller one and differs from the unclipped one).
    """
    adv = advantages.unsqueeze(1) if advantages.ndim == 1 else advantages  # (M, 1) or (M, T)
    ratio = torch.exp(logp - old_logp)  # (M, T)
    clipped_ratio = torch.clamp(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
    s1, s2 = ratio * adv, clipped_ratio * adv
    is_clipped = ((ratio < 1.0 - clip_eps) & (adv < 0)) | ((ratio > 1.0 + clip_eps) & (adv > 0))
    return torch.min(s1, s2), ratio, is_clipped


def k3_kl(logp: torch.Tensor, ref_logp: torch.Tensor) -> torch.Tensor:
    """k3 estimator of KL(pi || pi_ref) per token: exp(ref - logp) - (ref - logp) - 1 (>= 0). (M, T)."""
    d = ref_logp - logp
    return torch.exp(d) - d - 1.0


def sequence_mean(per_token: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """1/M sum_j 1/L_j sum_l x_jl: the paper's per-sequence averaging. per_token, mask: (M, T). Scalar."""
    m = mask.to(per_token.dtype)
    return ((per_token * m).sum(-1) / m.sum(-1).clamp(min=1.0)).mean()


def masked_token_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over all valid tokens (for logging). x, mask: (M, T)."""
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp(min=1.0)


def grpo_loss(
    logp: torch.Tensor,
    old_logp: torch.Tensor,
    ref_logp: torch.Tensor | None,
    advantages: torch.Tensor,
    mask: torch.Tensor,
    *,
    clip_eps: float = 0.2,
    beta: float = 0.04,
    pg_mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """-J_GRPO and logging statistics.

    logp: (M, T) current policy log-probs of the sampled tokens (with grad); old_logp: (M, T)
    the sampling policy's (detached); ref_logp: (M, T) the frozen reference's, or None when
    beta == 0; advantages: (M,); mask: (M, T) 1 on completion tokens. pg_mask: (M, T), the
    tokens the advantage term averages over (None: ``mask``, the paper); the KL term keeps
    ``mask``, so -J = -(1/M sum_j [mean_{pg_mask} s_jl - beta mean_{mask} kl_jl]).
    """
    surrogate, ratio, is_clipped = clipped_surrogate(logp, old_logp, advantages, clip_eps)
    stats: dict[str, float] = {}
    objective = sequence_mean(surrogate, mask if pg_mask is None else pg_mask)
    if beta != 0.0:
        if ref_logp is None:
            raise ValueError("beta != 0 needs the reference log-probs")
        kl = k3_kl(logp, ref_logp)
        objective = objective - beta * sequence_mean(kl, mask)
        stats["kl"] = float(masked_token_mean(kl.detach(), mask))
    loss = -objective
    stats["clip_frac"] = float(masked_token_mean(is_clipped.float(), mask))
    stats["ratio_mean"] = float(masked_token_mean(ratio.detach(), mask))
    stats["policy_loss"] = float(-sequence_mean(surrogate.detach(), mask))
    return loss, stats


def decoder_anchor_loss(velocity: torch.Tensor, behavior_logits: torch.Tensor, ref_velocity: torch.Tensor,
                        ref_behavior_logits: torch.Tensor, lambda_omega: float = 0.5) -> tuple[torch.Tensor, dict[str, float]]:
    """Mean over rows of KL(p_ref || p_theta) of the behavior head plus the velocity distance
    |v - v_ref|_1 + lambda_omega |omega - omega_ref| (the action loss's form).

    velocity, ref_velocity: (M, 3); behavior_logits, ref_behavior_logits: (M, K). Zero exactly
    when the decoder acts the same on both sets of states."""
    logp = behavior_logits.float().log_softmax(-1)
    ref_logp = ref_behavior_logits.float().log_softmax(-1)
    kl = (ref_logp.exp() * (ref_logp - logp)).sum(-1)  # (M,)
    v, rv = velocity.float(), ref_velocity.float()
    loc = (v[:, :2] - rv[:, :2]).abs().sum(-1) + lambda_omega * (v[:, 2] - rv[:, 2]).abs()  # (M,)
    loss = (kl + loc).mean()
    return loss, {"anchor": float(loss.detach()), "anchor_beh_kl": float(kl.detach().mean()), "anchor_loc": float(loc.detach().mean())}


__all__ = [
    "decoder_anchor_loss",
    "selective_log_softmax",
    "rewards_to_tensor",
    "combine_rewards",
    "nanstd",
    "GroupStats",
    "group_advantages",
    "advantage_contributions",
    "clipped_surrogate",
    "k3_kl",
    "sequence_mean",
    "masked_token_mean",
    "grpo_loss",
]
