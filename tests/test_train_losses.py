"""SFT loss terms against hand-computed values."""

import math

import pytest
import torch

from mobilevla.train.losses import (
    IGNORE_INDEX,
    SFTLossWeights,
    beh_loss,
    cot_loss,
    loc_loss,
    loc_loss_per_sample,
    sequence_nll,
    sft_loss,
)


def _logits_from_probs(rows):
    return torch.log(torch.tensor(rows, dtype=torch.float32))


def test_cot_loss_masks_prompt_and_shifts():
    # One sequence of 3 positions over a 2-token vocabulary. Position 0 predicts label[1],
    # position 1 predicts label[2]; label[0] is never a target after the shift.
    logits = _logits_from_probs([[[0.25, 0.75], [0.5, 0.5], [0.9, 0.1]]])  # (1, 3, 2)
    labels = torch.tensor([[IGNORE_INDEX, 1, 0]])
    # targets: p(1 | pos0) = 0.75, p(0 | pos1) = 0.5
    expected = -(math.log(0.75) + math.log(0.5)) / 2
    assert cot_loss(logits, labels).item() == pytest.approx(expected, rel=1e-6)
    assert cot_loss(logits, labels, reduction="sum").item() == pytest.approx(2 * expected, rel=1e-6)
    # masking the second target leaves only the first
    labels2 = torch.tensor([[IGNORE_INDEX, 1, IGNORE_INDEX]])
    assert cot_loss(logits, labels2).item() == pytest.approx(-math.log(0.75), rel=1e-6)


def test_cot_loss_averages_over_tokens_of_the_batch_and_handles_empty():
    logits = _logits_from_probs([[[0.5, 0.5], [0.2, 0.8]], [[0.1, 0.9], [0.5, 0.5]]])  # (2, 2, 2)
    labels = torch.tensor([[0, 1], [0, IGNORE_INDEX]])  # one target in row 0, none in row 1
    assert cot_loss(logits, labels).item() == pytest.approx(-math.log(0.5), rel=1e-6)
    empty = torch.full((2, 2), IGNORE_INDEX)
    assert cot_loss(logits, empty).item() == 0.0
    nll, n = sequence_nll(logits, labels)
    assert nll.tolist() == pytest.approx([-math.log(0.5), 0.0], rel=1e-6)
    assert n.tolist() == [1.0, 0.0]


def test_loc_loss_l1_with_half_weight_on_omega():
    pred = torch.tensor([[0.5, 0.1, 0.3], [0.0, 0.0, -1.0]])
    tgt = torch.tensor([[0.2, -0.1, 0.0], [0.0, 0.0, 1.0]])
    # row 0: |0.3| + |0.2| + 0.5*|0.3| = 0.65 ; row 1: 0.5*2 = 1.0
    assert loc_loss_per_sample(pred, tgt).tolist() == pytest.approx([0.65, 1.0], rel=1e-6)
    assert loc_loss(pred, tgt, torch.tensor([1.0, 1.0])).item() == pytest.approx(0.825, rel=1e-6)
    assert loc_loss(pred, tgt, torch.tensor([0.0, 1.0])).item() == pytest.approx(1.0, rel=1e-6)
    assert loc_loss_per_sample(pred, tgt, lambda_omega=1.0).tolist() == pytest.approx([0.8, 2.0], rel=1e-6)


def test_masked_action_terms_ignore_invalid_targets_and_their_gradient():
    pred = torch.tensor([[0.5, 0.0, 0.0], [1.0, 1.0, 1.0]], requires_grad=True)
    tgt = torch.tensor([[0.0, 0.0, 0.0], [float("nan"), 0.0, 0.0]])  # row 1 has no target
    loss = loc_loss(pred, tgt, torch.tensor([1.0, 0.0]))
    assert loss.item() == pytest.approx(0.5)
    loss.backward()
    assert torch.isfinite(pred.grad).all() and pred.grad[1].abs().sum() == 0
    # no valid target at all: exactly 0
    assert loc_loss(pred.detach(), tgt, torch.zeros(2)).item() == 0.0


def test_beh_loss_cross_entropy_with_mask():
    logits = _logits_from_probs([[0.7, 0.2, 0.1], [0.3, 0.3, 0.4]])
    target = torch.tensor([0, 2])
    assert beh_loss(logits, target, torch.tensor([1, 1])).item() == pytest.approx(
        -(math.log(0.7) + math.log(0.4)) / 2, rel=1e-6
    )
    assert beh_loss(logits, torch.tensor([0, -1]), torch.tensor([1, 0])).item() == pytest.approx(-math.log(0.7), rel=1e-6)


def test_sft_loss_combines_terms_with_lambdas():
    lm = _logits_from_probs([[[0.25, 0.75], [0.5, 0.5]]])
    labels = torch.tensor([[IGNORE_INDEX, 1]])
    vel_p, vel_t = torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([[0.0, 0.0, 0.0]])
    beh_l = _logits_from_probs([[0.5, 0.5]])
    total, parts = sft_loss(
        lm, labels,
        velocity_pred=vel_p, velocity_target=vel_t, loc_mask=torch.tensor([1.0]),
        behavior_logits=beh_l, behavior_target=torch.tensor([1]), beh_mask=torch.tensor([1.0]),
        weights=SFTLossWeights(lambda_loc=2.0, lambda_beh=3.0),
    )
    expected = -math.log(0.75) + 2.0 * 1.0 + 3.0 * -math.log(0.5)
    assert total.item() == pytest.approx(expected, rel=1e-6)
    assert parts["loss_cot"] == pytest.approx(-math.log(0.75), rel=1e-6)
    assert parts["loss_loc"] == pytest.approx(1.0) and parts["loss_beh"] == pytest.approx(math.log(2), rel=1e-6)
    # stage 1: the LM term alone
    total1, parts1 = sft_loss(lm, labels)
    assert total1.item() == pytest.approx(-math.log(0.75), rel=1e-6) and "loss_loc" not in parts1
    with pytest.raises(ValueError, match="velocity_target"):
        sft_loss(lm, labels, velocity_pred=vel_p)


def test_beh_loss_class_weights_hand_computed():
    import math

    import torch

    from mobilevla.train.losses import balanced_class_weights, beh_loss

    # labels: class 0 three times, class 1 once -> n / (k n_c) = 4/(2*3), 4/(2*1); class 2 absent -> 0
    w = balanced_class_weights([0, 0, 0, 1], 3)
    assert torch.allclose(w, torch.tensor([4 / 6, 2.0, 0.0]))
    logits = torch.tensor([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [5.0, 5.0, 5.0]])
    target = torch.tensor([0, 1, 2])
    mask = torch.tensor([1.0, 1.0, 0.0])  # the third sample has no behavior target
    ce0 = -math.log(math.exp(2) / (math.exp(2) + 2))
    ce1 = -math.log(math.e / (math.e + 2))
    expect = (4 / 6 * ce0 + 2.0 * ce1) / (4 / 6 + 2.0)
    assert beh_loss(logits, target, mask, w).item() == pytest.approx(expect, rel=1e-6)
    # without weights: the paper's plain mean over the masked samples
    assert beh_loss(logits, target, mask).item() == pytest.approx((ce0 + ce1) / 2, rel=1e-6)


def test_goal_claim_weight_scales_only_the_claim_token_of_a_real_tokenized_rationale():
    from mobilevla.model.tokenizer import goal_claim_token_ids, train_tokenizer
    from mobilevla.train.losses import IGNORE_INDEX, SFTLossWeights, goal_claim_positions, weighted_cot_loss

    texts = ["<think>The goal is not in view yet. I keep moving.</think>", "<think>The goal is in view: the red chair. I stop.</think>"]
    tok = train_tokenizer(texts * 30)
    key = goal_claim_token_ids(tok)
    rows = [[7, 7, *tok(t, add_special_tokens=False).input_ids] for t in texts]  # two prompt tokens first
    width = max(map(len, rows))
    labels = torch.tensor([[IGNORE_INDEX, IGNORE_INDEX, *r[2:]] + [IGNORE_INDEX] * (width - len(r)) for r in rows])
    at = goal_claim_positions(labels, key)
    assert at.sum(-1).tolist() == [1, 1]  # one deciding token per rationale ...
    assert [tok.decode([int(labels[b][at[b]][0])]) for b in range(2)] == [" not", " in"]  # ... and it is the claim
    torch.manual_seed(0)
    lp = -torch.rand(labels.shape) * (labels != IGNORE_INDEX)  # (B, L) log p of each label token
    sel = labels != IGNORE_INDEX
    plain = -lp[sel].mean()
    same, claim1 = weighted_cot_loss(lp, labels, SFTLossWeights(goal_claim_weight=1.0, goal_claim_ids=key))
    assert float(same) == pytest.approx(float(plain))
    heavy, claim = weighted_cot_loss(lp, labels, SFTLossWeights(goal_claim_weight=10.0, goal_claim_ids=key))
    assert float(claim) == pytest.approx(float(-lp[at].mean())) == pytest.approx(float(claim1))
    assert float(heavy) == pytest.approx(float(plain) + 9 * float(-lp[at].sum()) / int(sel.sum()))
    none = labels.masked_fill(at, IGNORE_INDEX)  # no claim in the batch: the plain mean, no claim CE
    loss, c = weighted_cot_loss(lp, none, SFTLossWeights(goal_claim_weight=10.0, goal_claim_ids=key))
    assert c is None and float(loss) == pytest.approx(float(-lp[none != IGNORE_INDEX].mean()))
