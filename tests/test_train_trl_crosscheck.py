"""Our GRPO pieces against TRL's own functions on the same tensors (reference.md section 6).

TRL's GRPO loss lives in ``GRPOTrainer._compute_loss``; it is called here unbound on a small
namespace holding exactly the trainer attributes that the plain "grpo" loss type reads (its
log-prob hook returns the log-probs of fixed logits computed with TRL's own
``selective_log_softmax``), so the arithmetic compared is TRL's code, unchanged.
"""

from collections import defaultdict
from types import SimpleNamespace

import pytest
import torch

trl_utils = pytest.importorskip("trl.trainer.utils")
trl_grpo = pytest.importorskip("trl.trainer.grpo_trainer")

from mobilevla.train.grpo_math import (  # noqa: E402
    combine_rewards,
    group_advantages,
    grpo_loss,
    nanstd,
    rewards_to_tensor,
    selective_log_softmax,
)


def test_selective_log_softmax_matches_trl():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 5, 11, generator=g)
    idx = torch.randint(0, 11, (3, 5), generator=g)
    for t in (1.0, 0.7):
        torch.testing.assert_close(
            selective_log_softmax(logits, idx, temperature=t), trl_utils.selective_log_softmax(logits, idx, temperature=t)
        )


def test_nanstd_and_group_advantages_match_trl():
    nan = float("nan")
    rewards = torch.tensor([0.1, 0.9, nan, 0.4, 1.2, 1.2, 0.0, 2.2])
    G = 4
    torch.testing.assert_close(nanstd(rewards.view(-1, G), dim=1), trl_utils.nanstd(rewards.view(-1, G), dim=1))
    # TRL's advantage code (GRPOTrainer._generate_and_score_completions, "group" scaling)
    mean = torch.nanmean(rewards.view(-1, G), dim=1).repeat_interleave(G)
    std = trl_utils.nanstd(rewards.view(-1, G), dim=1).repeat_interleave(G)
    trl_adv = torch.nan_to_num((rewards - mean) / (std + 1e-4), nan=0.0)
    ours, _ = group_advantages(rewards, G, eps=1e-4)
    torch.testing.assert_close(ours, trl_adv)


def test_reward_combination_matches_trl_sum_then_normalize():
    per_func = rewards_to_tensor([[1.0, None, 0.5, 0.0], [1.0, None, None, 1.0], [0.0, None, 1.0, 1.0]])
    w = torch.tensor([1.0, 1.0, 0.2])
    trl_r = (per_func * w.unsqueeze(0)).nansum(dim=1)
    trl_r[torch.isnan(per_func).all(dim=1)] = torch.nan
    torch.testing.assert_close(combine_rewards(per_func, w), trl_r, equal_nan=True)


def _trl_loss(logits, completion_ids, completion_mask, old_logps, ref_logps, advantages, beta, eps):
    def per_token(model, input_ids, attention_mask, logits_to_keep, **kw):
        logps = trl_utils.selective_log_softmax(logits, completion_ids)
        return logps, trl_utils.entropy_from_logits(logits), None

    B, T = completion_ids.shape
    fake = SimpleNamespace(
        _get_per_token_logps_and_entropies=per_token,
        aux_loss_enabled=False,
        top_entropy_quantile=1.0,
        use_vllm=False,
        vllm_importance_sampling_correction=False,
        off_policy_mask_threshold=None,
        importance_sampling_level="token",
        beta=beta,
        loss_type="grpo",
        epsilon_low=eps,
        epsilon_high=eps,
        args=SimpleNamespace(use_bias_correction_kl=False, delta=None),
        model=SimpleNamespace(training=True),
        current_gradient_accumulation_steps=1,
        _entropy_bonus_enabled=False,
        _metrics={"train": defaultdict(list)},
        accelerator=SimpleNamespace(
            reduce=lambda x, reduction="sum": x, gather=lambda x: x, gather_for_metrics=lambda x: x
        ),
    )
    inputs = {
        "prompt_ids": torch.zeros(B, 1, dtype=torch.long),
        "prompt_mask": torch.ones(B, 1, dtype=torch.long),
        "completion_ids": completion_ids,
        "completion_mask": completion_mask,
        "advantages": advantages,
        "old_per_token_logps": old_logps,
        "ref_per_token_logps": ref_logps,
    }
    loss = trl_grpo.GRPOTrainer._compute_loss(fake, None, inputs)
    return loss, fake._metrics["train"]


@pytest.mark.parametrize("beta", [0.0, 0.04])
def test_grpo_loss_matches_trl_compute_loss(beta):
    g = torch.Generator().manual_seed(1)
    M, T, V = 8, 6, 13
    logits = torch.randn(M, T, V, generator=g)
    ids = torch.randint(0, V, (M, T), generator=g)
    lengths = torch.tensor([6, 3, 1, 6, 4, 2, 5, 6])
    mask = (torch.arange(T).unsqueeze(0) < lengths.unsqueeze(1)).long()
    logp = selective_log_softmax(logits, ids)
    old = logp + 0.3 * torch.randn(M, T, generator=g)  # ratios far from 1: clipping acts
    ref = logp + 0.5 * torch.randn(M, T, generator=g)
    rewards = torch.randn(M, generator=g)
    adv, _ = group_advantages(rewards, 4)
    ours, stats = grpo_loss(logp, old, ref if beta else None, adv, mask, clip_eps=0.2, beta=beta)
    theirs, metrics = _trl_loss(logits, ids, mask, old, ref, adv, beta, 0.2)
    torch.testing.assert_close(ours, theirs)
    assert stats["clip_frac"] == pytest.approx(metrics["clip_ratio/region_mean"][0], rel=1e-6)
    assert stats["clip_frac"] > 0
    if beta:
        assert stats["kl"] == pytest.approx(metrics["kl"][0], rel=1e-5)
