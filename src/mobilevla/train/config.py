"""Training configuration (owned by ``mobilevla.train``): both SFT stages and offline GRPO.

Defaults are the paper's (Implementation details, SFT and GRPO sections).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SFTConfig:
    lr: float = 2e-4
    weight_decay: float = 0.01
    warmup_ratio: float = 0.03
    scheduler: str = "cosine"
    epochs: int = 3
    batch_size: int = 8
    grad_accum: int = 1
    lambda_omega: float = 0.5  # L_loc = |v - v*|_1 + lambda_omega * |w - w*|
    lambda_loc: float = 1.0
    lambda_beh: float = 1.0
    bf16: bool = False
    max_grad_norm: float = 1.0
    log_every: int = 10
    save_every: int = 0  # steps; 0 = end of each epoch


@dataclass
class GRPOConfig:
    num_generations: int = 8  # N candidates per input
    inputs_per_update: int = 5
    steps: int = 1000
    lr: float = 1e-6
    beta: float = 0.04  # KL to the frozen reference (k3 estimator)
    clip_eps: float = 0.2
    epochs_per_batch: int = 1  # >1 lets the clipped ratio act
    lambda_mov: float = 1.0
    lambda_beh: float = 1.0
    lambda_fmt: float = 0.2
    s_v: float = 1.0
    s_omega: float = 1.0
    adv_eps: float = 1e-4
    temperature: float = 1.0
    top_p: float = 1.0
    max_new_tokens: int = 64
    objective: str = "grpo"  # grpo | ppo | reward_sft
    bf16: bool = False
    log_every: int = 1
