"""PPO with a value head: the paper's PPO-vs-GRPO ablation (Appendix A).

The value head reads the policy's last-layer hidden states, detached, so that the policy
receives exactly the gradient GRPO would (clipped surrogate + beta k3 KL), only with GAE
token advantages from V instead of group-relative ones. V(c_l) is read at the position whose
logits predict completion token l. Sequence rewards are placed on the last token.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn as nn

from .grpo_math import masked_token_mean
from .ppo_math import gae, ppo_loss, terminal_rewards, whiten
from .rollout import gather_completion


class ValueHead(nn.Module):
    """V(h) = w^T LayerNorm(h) + b on (detached) hidden states. (M, T, d) -> (M, T)."""

    def __init__(self, d: int):
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.out = nn.Linear(d, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.out(self.norm(h.float())).squeeze(-1)


def value_positions(positions: torch.Tensor) -> torch.Tensor:
    """The state c_l is the hidden state one position before completion token l."""
    return (positions - 1).clamp(min=0)


def ppo_update(model, ref, value_head: ValueHead, rollout, batch, positions, gcfg, optimizer, acc, params) -> dict[str, Any]:
    """Several optimisation epochs of PPO on one rollout batch; returns logged statistics."""
    mask = rollout.completion_mask
    vpos = value_positions(positions)
    with torch.no_grad():
        out = model(batch, run_decoder=False)
        old_logp = gather_completion(out["token_logprobs"], positions, mask).detach()
        old_values = gather_completion(value_head(out["hidden"].detach()), vpos, mask).detach()
        ref_logp = None
        if gcfg.beta != 0.0:
            ref_logp = gather_completion(ref(batch, run_decoder=False)["token_logprobs"], positions, mask)
    tok_r = terminal_rewards(rollout.rewards, mask).to(old_values.device)
    adv, returns = gae(tok_r, old_values, mask.to(old_values.device), gcfg.ppo_gamma, gcfg.ppo_lam)
    adv = whiten(adv, mask.to(adv.device))
    stats: dict[str, Any] = {}
    for _ in range(gcfg.epochs_per_batch):
        with acc.autocast():
            out = model(batch, run_decoder=False)
            logp = gather_completion(out["token_logprobs"], positions, mask)
            values = gather_completion(value_head(out["hidden"].detach()), vpos, mask)
            loss, stats = ppo_loss(
                logp, old_logp, ref_logp, adv, values, old_values, returns, mask.to(logp.device),
                clip_eps=gcfg.clip_eps, beta=gcfg.beta, vf_coef=gcfg.vf_coef, value_clip=gcfg.value_clip,
            )
        optimizer.zero_grad(set_to_none=True)
        acc.backward(loss)
        if gcfg.max_grad_norm > 0:
            acc.clip_grad_norm_(params, gcfg.max_grad_norm)
        optimizer.step()
    m = mask.to(adv.device)
    stats.update(adv_mean=float(masked_token_mean(adv, m)), value_mean=float(masked_token_mean(old_values, m)), loss=float(loss.detach()))
    return stats


__all__ = ["ValueHead", "value_positions", "ppo_update"]
