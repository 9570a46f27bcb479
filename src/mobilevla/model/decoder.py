"""The reasoning-conditioned action decoder (paper, "Reasoning-Conditioned Action Decoder")
and the ablation variants of its tables.

Keys and values are ``K = [H_obs; H_rea]`` (B, N_obs + L_r, d) with a padding mask, so only
observation and reasoning tokens are ever attended. Variants (``DecoderConfig.variant``):

* ``dual_query`` (the paper's Dual-Query Dual-Head): queries q_loc, q_beh; one cross-attention
  layer, 8 heads, width d; D_loc(h_loc) -> (Vx, Vy, omega), D_beh(h_beh) -> behavior logits.
* ``shared_query_dual_head``: one query, its h feeds both heads.
* ``single_query``: one query, one joint head -> 3 + |A_beh| outputs.
* ``mean_pool_mlp``: masked mean of K, one joint MLP head.

``conditioning``: ``obs+reasoning`` (the paper), ``obs`` or ``reasoning`` only.
A row with no valid key at all (e.g. reasoning-only conditioning and an empty reasoning)
gets h = 0 rather than NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from .config import DecoderConfig

VARIANTS = ("dual_query", "shared_query_dual_head", "single_query", "mean_pool_mlp")
CONDITIONINGS = ("obs+reasoning", "obs", "reasoning")


@dataclass
class DecoderOutput:
    velocity: torch.Tensor  # (B, 3) Vx m/s, Vy m/s, omega rad/s
    behavior_logits: torch.Tensor  # (B, K)

    def behavior_probs(self) -> torch.Tensor:
        return self.behavior_logits.float().softmax(-1)


def _head(d: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d, hidden), nn.GELU(), nn.Linear(hidden, out))


class ActionDecoder(nn.Module):
    def __init__(self, d: int, num_behaviors: int, cfg: DecoderConfig):
        super().__init__()
        if cfg.variant not in VARIANTS:
            raise ValueError(f"unknown decoder variant {cfg.variant!r}; expected one of {list(VARIANTS)}")
        if cfg.conditioning not in CONDITIONINGS:
            raise ValueError(f"unknown decoder conditioning {cfg.conditioning!r}; expected one of {list(CONDITIONINGS)}")
        if d % cfg.num_heads:
            raise ValueError(f"decoder width {d} is not divisible by decoder.num_heads={cfg.num_heads}")
        self.cfg = cfg
        self.d, self.k = d, num_behaviors
        hidden = cfg.head_hidden or d
        nq = {"dual_query": 2, "shared_query_dual_head": 1, "single_query": 1, "mean_pool_mlp": 0}[cfg.variant]
        if nq:
            self.queries = nn.Parameter(torch.randn(nq, d) * d**-0.5)  # (nq, d)
            self.attn = nn.ModuleList(
                nn.MultiheadAttention(d, cfg.num_heads, dropout=cfg.dropout, batch_first=True) for _ in range(cfg.num_layers)
            )
        self.norm = nn.LayerNorm(d)
        if cfg.variant in ("dual_query", "shared_query_dual_head"):
            self.loc_head = _head(d, hidden, 3)
            self.beh_head = _head(d, hidden, num_behaviors)
        else:
            self.joint_head = _head(d, hidden, 3 + num_behaviors)

    def keys(self, h_obs, obs_mask, h_rea, rea_mask) -> tuple[torch.Tensor, torch.Tensor]:
        """K (B, N, d) and its validity mask (B, N) under the configured conditioning."""
        c = self.cfg.conditioning
        if c == "obs":
            return h_obs, obs_mask
        if c == "reasoning":
            return h_rea, rea_mask
        return torch.cat([h_obs, h_rea], 1), torch.cat([obs_mask, rea_mask], 1)

    def forward(
        self,
        h_obs: torch.Tensor,  # (B, N_obs, d)
        obs_mask: torch.Tensor,  # (B, N_obs) bool, True = valid
        h_rea: torch.Tensor,  # (B, L_r, d)
        rea_mask: torch.Tensor,  # (B, L_r) bool, True = valid
    ) -> DecoderOutput:
        K, valid = self.keys(h_obs, obs_mask.bool(), h_rea, rea_mask.bool())
        dtype = self.norm.weight.dtype
        K = K.to(dtype)
        B = K.shape[0]
        any_valid = valid.any(1)  # (B,)
        if self.cfg.variant == "mean_pool_mlp":
            w = valid.to(dtype).unsqueeze(-1)  # (B, N, 1)
            h = (K * w).sum(1) / w.sum(1).clamp(min=1.0)  # (B, d)
            h = h.unsqueeze(1)  # (B, 1, d)
        else:
            # rows without any valid key attend to one dummy (zero) key, then are zeroed
            safe = torch.where(any_valid[:, None], ~valid, torch.zeros_like(valid))  # True = ignore
            Ks = torch.where(any_valid[:, None, None], K, torch.zeros_like(K))
            h = self.queries.to(dtype).unsqueeze(0).expand(B, -1, -1)  # (B, nq, d)
            for i, layer in enumerate(self.attn):
                a, _ = layer(h, Ks, Ks, key_padding_mask=safe, need_weights=False)  # (B, nq, d)
                h = a if i == 0 else h + a
            h = torch.where(any_valid[:, None, None], h, torch.zeros_like(h))
        h = self.norm(h)
        if self.cfg.variant == "dual_query":
            return DecoderOutput(self.loc_head(h[:, 0]), self.beh_head(h[:, 1]))
        if self.cfg.variant == "shared_query_dual_head":
            return DecoderOutput(self.loc_head(h[:, 0]), self.beh_head(h[:, 0]))
        out = self.joint_head(h[:, 0])  # (B, 3 + K)
        return DecoderOutput(out[:, :3], out[:, 3:])


def build_decoder(d: int, num_behaviors: int, cfg: DecoderConfig) -> ActionDecoder:
    return ActionDecoder(d, num_behaviors, cfg)
