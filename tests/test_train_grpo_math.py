"""GRPO / PPO / reward-weighted SFT math against hand-computed values."""

import math

import pytest
import torch

from mobilevla.train.grpo_math import (
    advantage_contributions,
    clipped_surrogate,
    combine_rewards,
    group_advantages,
    grpo_loss,
    k3_kl,
    rewards_to_tensor,
    selective_log_softmax,
    sequence_mean,
)
from mobilevla.train.ppo_math import gae, ppo_loss, terminal_rewards, value_loss, whiten
from mobilevla.train.reward_sft_math import reward_weighted_nll, reward_weights

NAN = float("nan")


def test_selective_log_softmax_matches_log_softmax_gather():
    logits = torch.tensor([[[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]])
    idx = torch.tensor([[2, 1]])
    z = math.log(math.e + math.e**2 + math.e**3)
    out = selective_log_softmax(logits, idx)
    assert out.tolist()[0] == pytest.approx([3.0 - z, -math.log(3)], rel=1e-6)
    out_t = selective_log_softmax(logits, idx, temperature=2.0)
    z2 = math.log(math.e**0.5 + math.e + math.e**1.5)
    assert out_t[0, 0].item() == pytest.approx(1.5 - z2, rel=1e-6)


def test_rewards_combined_with_weights_and_none():
    per_func = rewards_to_tensor([[1.0, None, 0.5], [1.0, None, None], [0.0, None, 1.0]])  # mov, beh, fmt
    assert per_func.shape == (3, 3)
    r = combine_rewards(per_func, [1.0, 1.0, 0.2])
    assert r[0].item() == pytest.approx(2.0)
    assert math.isnan(r[1].item())  # every term None -> unscorable
    assert r[2].item() == pytest.approx(0.5 + 0.2)
    with pytest.raises(ValueError):
        combine_rewards(per_func, [1.0, 1.0])


def test_group_advantages_by_hand():
    # two groups of N=4; group 1 rewards 0,1,2,3: mean 1.5, unbiased std sqrt(5/3)
    rewards = torch.tensor([0.0, 1.0, 2.0, 3.0, 1.0, 1.0, 1.0, 1.0])
    adv, st = group_advantages(rewards, 4, eps=0.0)
    s = math.sqrt(5.0 / 3.0)
    assert adv[:4].tolist() == pytest.approx([-1.5 / s, -0.5 / s, 0.5 / s, 1.5 / s], rel=1e-6)
    assert adv[4:].tolist() == [0.0] * 4  # equal rewards: no signal
    assert st.mean.tolist() == pytest.approx([1.5, 1.0]) and st.frac_zero_std == 0.5
    adv_eps, _ = group_advantages(rewards, 4, eps=1e-4)
    assert adv_eps[3].item() == pytest.approx(1.5 / (s + 1e-4), rel=1e-6)


def test_unscaled_advantages_keep_each_groups_reward_spread():
    # scale=False (grpo.scale_rewards=none): A = r - mean, so a near-tie stays near zero while
    # the scaled advantages of the two groups are the same
    rewards = torch.tensor([0.0, 1.0, 2.0, 3.0, 1.0, 1.001, 1.002, 1.003])
    adv, st = group_advantages(rewards, 4, eps=0.0, scale=False)
    assert adv[:4].tolist() == pytest.approx([-1.5, -0.5, 0.5, 1.5], rel=1e-6)
    assert adv[4:].tolist() == pytest.approx([-0.0015, -0.0005, 0.0005, 0.0015], abs=1e-6)
    scaled, _ = group_advantages(rewards, 4, eps=0.0)
    assert scaled[4:].tolist() == pytest.approx(scaled[:4].tolist(), rel=1e-3)
    assert st.std[1].item() == pytest.approx(0.001 * math.sqrt(5.0 / 3.0), rel=1e-3)
    nan_group, _ = group_advantages(torch.tensor([NAN, 0.0, 2.0, NAN]), 4, scale=False)
    assert nan_group.tolist() == pytest.approx([0.0, -1.0, 1.0, 0.0])


def test_unscorable_samples_get_zero_advantage_and_leave_the_baseline():
    rewards = torch.tensor([NAN, 0.0, 2.0, NAN])
    adv, st = group_advantages(rewards, 4, eps=0.0)
    # scorable: 0, 2 -> mean 1, unbiased std sqrt(2)
    assert adv.tolist() == pytest.approx([0.0, -1 / math.sqrt(2), 1 / math.sqrt(2), 0.0], rel=1e-6)
    # a group with a single scorable candidate has no std: all zero
    adv1, _ = group_advantages(torch.tensor([NAN, 1.0, NAN, NAN]), 4)
    assert adv1.tolist() == [0.0] * 4
    with pytest.raises(ValueError):
        group_advantages(torch.zeros(6), 4)


def test_clipped_surrogate_and_clip_mask():
    old = torch.zeros(2, 3)
    logp = torch.log(torch.tensor([[1.5, 0.9, 1.1], [1.5, 0.5, 1.0]]))
    adv = torch.tensor([1.0, -2.0])
    s, ratio, clipped = clipped_surrogate(logp, old, adv, clip_eps=0.2)
    # A>0: min(r, clip(r)) ; A<0: min(-2r, -2 clip(r))
    assert s[0].tolist() == pytest.approx([1.2, 0.9, 1.1], rel=1e-6)
    assert s[1].tolist() == pytest.approx([-3.0, -1.6, -2.0], rel=1e-6)
    assert clipped.tolist() == [[True, False, False], [False, True, False]]
    assert ratio[1, 1].item() == pytest.approx(0.5, rel=1e-6)


def test_k3_kl_by_hand():
    logp = torch.log(torch.tensor([0.5, 0.25, 0.1]))
    ref = torch.log(torch.tensor([0.25, 0.25, 0.2]))
    # exp(ref-logp) - (ref-logp) - 1 with ratio q = ref/p
    expect = [q - math.log(q) - 1 for q in (0.5, 1.0, 2.0)]
    assert k3_kl(logp, ref).tolist() == pytest.approx(expect, rel=1e-5)
    assert (k3_kl(torch.randn(100), torch.randn(100)) >= 0).all()


def test_sequence_mean_is_per_sequence_then_over_sequences():
    x = torch.tensor([[1.0, 3.0, 100.0], [4.0, 100.0, 100.0]])
    mask = torch.tensor([[1, 1, 0], [1, 0, 0]])
    assert sequence_mean(x, mask).item() == pytest.approx((2.0 + 4.0) / 2)  # not (1+3+4)/3


def _two_sequences():
    """2 sequences, lengths 2 and 1; old == current for seq 0, ratio 1.5 (clipped at 1.2) on seq 1.
    Returns logp (with grad), old, ref, advantages, mask."""
    logp = torch.log(torch.tensor([[0.5, 0.5], [0.3, 1.0]])).requires_grad_()
    old = torch.log(torch.tensor([[0.5, 0.5], [0.2, 1.0]]))
    ref = torch.log(torch.tensor([[0.25, 0.5], [0.3, 1.0]]))
    return logp, old, ref, torch.tensor([1.0, 2.0]), torch.tensor([[1, 1], [1, 0]])


def test_grpo_loss_by_hand():
    logp, old, ref, adv, mask = _two_sequences()
    loss, st = grpo_loss(logp, old, ref, adv, mask, clip_eps=0.2, beta=0.1)
    kl00 = 0.5 - math.log(0.5) - 1
    seq0 = ((1.0 - 0.1 * kl00) + 1.0) / 2
    seq1 = 1.2 * 2.0
    assert loss.item() == pytest.approx(-(seq0 + seq1) / 2, rel=1e-5)
    assert st["clip_frac"] == pytest.approx(1 / 3) and st["kl"] == pytest.approx(kl00 / 3, rel=1e-5)
    loss.backward()
    assert logp.grad[1, 0].item() == 0.0  # clipped token: no gradient
    assert logp.grad[0, 0].item() != 0.0
    with pytest.raises(ValueError):
        grpo_loss(logp, old, None, adv, mask, beta=0.04)


def test_grpo_loss_with_the_advantage_on_the_answer_tokens_only():
    # the same two sequences; pg_mask keeps token 1 of seq 0 (the answer) and nothing of seq 1
    logp, old, ref, adv, mask = _two_sequences()
    pg = torch.tensor([[0, 1], [0, 0]])
    loss, st = grpo_loss(logp, old, ref, adv, mask, clip_eps=0.2, beta=0.1, pg_mask=pg)
    kl00 = 0.5 - math.log(0.5) - 1
    # advantage term: seq 0 averages its one answer token (ratio 1 -> 1.0), seq 1 has none (0);
    # KL term over every completion token as before
    assert loss.item() == pytest.approx(-((1.0 + 0.0) / 2 - 0.1 * (kl00 / 2 + 0.0) / 2), rel=1e-5)
    loss.backward()
    assert logp.grad[1, 0].item() == 0.0  # no advantage and no KL (log p = ref) on seq 1
    # token 0 of seq 0: only the KL's gradient, d/dlogp[-0.1/4 * (exp(ref-logp) - (ref-logp) - 1)]
    assert logp.grad[0, 0].item() == pytest.approx(0.1 / 4 * (-0.5 + 1.0), rel=1e-4)
    full, _ = grpo_loss(logp.detach(), old, ref, adv, mask, clip_eps=0.2, beta=0.1, pg_mask=mask)
    paper, _ = grpo_loss(logp.detach(), old, ref, adv, mask, clip_eps=0.2, beta=0.1)
    assert full.item() == pytest.approx(paper.item(), rel=1e-6)  # pg_mask = mask is the paper's loss


def test_advantage_contributions_sum_to_one():
    # group of 2: mov differs by 1 (w 1), fmt differs by 1 (w 0.2), beh constant
    per_func = torch.tensor([[1.0, 1.0, 1.0], [0.0, 1.0, 0.0]])
    c = advantage_contributions(per_func, [1.0, 1.0, 0.2], 2)
    assert c.tolist() == pytest.approx([1 / 1.2, 0.0, 0.2 / 1.2], rel=1e-6)
    assert advantage_contributions(torch.ones(2, 3), [1, 1, 1], 2).tolist() == [0.0, 0.0, 0.0]


def test_terminal_rewards_and_gae_by_hand():
    mask = torch.tensor([[1, 1, 1], [1, 0, 0]])
    tr = terminal_rewards(torch.tensor([2.0, NAN]), mask)
    assert tr.tolist() == [[0.0, 0.0, 2.0], [0.0, 0.0, 0.0]]
    values = torch.tensor([[0.5, 1.0, 1.5], [0.3, 9.0, 9.0]])
    adv, ret = gae(tr, values, mask, gamma=1.0, lam=0.5)
    # seq0: d2 = 2 - 1.5 = 0.5; d1 = 0 + 1.5 - 1 = 0.5; d0 = 0 + 1 - 0.5 = 0.5
    # A2 = 0.5, A1 = 0.5 + 0.5*0.5 = 0.75, A0 = 0.5 + 0.5*0.75 = 0.875
    assert adv[0].tolist() == pytest.approx([0.875, 0.75, 0.5])
    assert ret[0].tolist() == pytest.approx([1.375, 1.75, 2.0])
    assert adv[1].tolist() == pytest.approx([-0.3, 0.0, 0.0])  # padding values ignored
    w = whiten(adv, mask)
    assert (w * mask).sum().item() == pytest.approx(0.0, abs=1e-6) and w[1, 1].item() == 0.0


def test_value_loss_clipping_and_ppo_loss():
    mask = torch.tensor([[1, 1]])
    v = torch.tensor([[1.0, 0.0]])
    old = torch.tensor([[0.0, 0.0]])
    ret = torch.tensor([[2.0, 1.0]])
    # tok0: max((1-2)^2, (0.2-2)^2) = 3.24 ; tok1: max(1, 1) = 1 ; 0.5 * mean = 1.06
    assert value_loss(v, old, ret, mask, clip=0.2).item() == pytest.approx(1.06, rel=1e-6)
    logp = torch.zeros(1, 2, requires_grad=True)
    loss, st = ppo_loss(logp, logp.detach(), logp.detach(), torch.tensor([[1.0, -1.0]]), v, old, ret, mask, vf_coef=0.5)
    assert loss.item() == pytest.approx(-0.0 + 0.5 * 1.06, rel=1e-6)
    assert st["kl"] == pytest.approx(0.0) and st["clip_frac"] == 0.0


def test_reward_weights_and_weighted_nll():
    w = reward_weights(torch.tensor([0.0, math.log(3.0), NAN]), temperature=1.0)
    assert w.tolist() == pytest.approx([0.5, 1.5, 0.0])  # 2 * softmax([0, log 3])
    tok = torch.log(torch.tensor([[0.5, 0.25], [0.5, 1.0]]))
    mask = torch.tensor([[1, 1], [1, 0]])
    nll = reward_weighted_nll(tok, mask, torch.tensor([1.0, 2.0]))
    expected = (1.0 * (math.log(2) + math.log(4)) / 2 + 2.0 * math.log(2)) / 2
    assert nll.item() == pytest.approx(expected, rel=1e-6)
