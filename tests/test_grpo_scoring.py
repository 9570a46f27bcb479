"""GRPO scoring: the shared-prompt pass, prompts repeated per candidate, one candidate at a
time, and any chunking give the same log-probabilities, the same update and the same logs
(float tolerance), on the real micro-sized model with prompts of different lengths."""

import copy

import pytest
import torch

from mobilevla.config import load_config
from mobilevla.train.toydata import corpus, make_toy_dataset

from test_train_loops import MICRO, one_thread  # noqa: E402, F401  (one_thread: autouse, one torch thread)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from mobilevla.model import MobileVLAPolicy
    from mobilevla.train.data import EncodedDataset, load_stage_records
    from mobilevla.train.rewards import RewardConfig
    from mobilevla.train.rollout import make_rollout
    from mobilevla.train.scoring import Sequences

    torch.set_num_threads(1)
    toy = make_toy_dataset(tmp_path_factory.mktemp("toy"), per_family=2, image_size=32)
    torch.manual_seed(0)
    pol = MobileVLAPolicy.build(load_config(overrides=MICRO), corpus=corpus())
    pol.set_stage("grpo")
    ds = EncodedDataset(load_stage_records([toy["step"]], "grpo"), pol.processor, with_target=False)
    lengths = [len(ds[i]["input_ids"]) for i in range(len(ds))]
    picks = [lengths.index(n) for n in sorted(set(lengths))[:3]]
    assert len(picks) == 3, "the toy data should give prompts of three different lengths"
    r = make_rollout(pol, [ds[i] for i in picks], RewardConfig(), 4, max_new_tokens=10, generator=torch.Generator().manual_seed(1))
    mask = r.completion_mask.clone()
    for j, n in enumerate([3, 10, 1, 7, 5, 2, 10, 4, 6, 9, 8, 1]):  # completions of different lengths
        mask[j, n:] = False
    seqs = Sequences(r.examples, r.completion_ids, mask, r.reasoning_mask & mask, group_size=4)
    adv = torch.linspace(-1.5, 1.5, 12)
    return pol, seqs, adv


def test_logprobs_equal_across_scoring_modes(setup):
    from mobilevla.train.scoring import row_chunks, score_all

    pol, seqs, _ = setup
    pol.eval()
    seq = score_all(pol, seqs, row_chunks(12, 4, "sequential", 0), "sequential")
    assert seq.shape == (12, seqs.completion_ids.shape[1])
    assert (seq[~seqs.completion_mask] == 0).all() and (seq[seqs.completion_mask] < 0).all()
    for mode, sb in (("shared", 0), ("shared", 5), ("repeated", 0), ("repeated", 5)):
        got = score_all(pol, seqs, row_chunks(12, 4, mode, sb), mode)
        torch.testing.assert_close(got, seq, atol=2e-5, rtol=1e-5, msg=f"{mode} score_batch={sb}")
    assert row_chunks(12, 4, "shared", 5) == [(0, 4), (4, 8), (8, 12)]  # whole groups per pass
    assert row_chunks(12, 4, "repeated", 5) == [(0, 5), (5, 10), (10, 12)]
    with pytest.raises(ValueError, match="scoring must be one of"):
        row_chunks(12, 4, "packed", 0)


def _update(pol, seqs, adv, mode, score_batch=64, epochs=2, temperature=1.0):
    from mobilevla.train.grpo import frozen_reference
    from mobilevla.train.scoring import grpo_update
    from mobilevla.train.sft import make_accelerator

    g = load_config(overrides=MICRO + [f"grpo.epochs_per_batch={epochs}", "grpo.max_grad_norm=0", "grpo.beta=0.04",
                                        f"grpo.score_batch={score_batch}", f"grpo.scoring={mode}",
                                        f"grpo.temperature={temperature}"]).grpo
    model = copy.deepcopy(pol)
    model.train()
    ref = frozen_reference(pol)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.SGD(params, lr=0.5)  # the step is the gradient itself: compares gradients, not Adam's signs
    before = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}
    stats = grpo_update(model, ref, seqs, adv, g, opt, make_accelerator(False), params)
    delta = {n: p.detach() - before[n] for n, p in model.named_parameters() if p.requires_grad}
    return stats, delta


def test_update_equal_across_scoring_modes(setup):
    pol, seqs, adv = setup
    ref_stats, ref_delta = _update(pol, seqs, adv, "sequential")
    assert ref_stats["scored_rows"] == 12 and ref_stats["kl"] > 0  # the second epoch has moved off pi_ref
    assert ref_stats["clip_frac"] > 0 and ref_stats["ratio_max_dev"] > 0.2  # and clipping acts
    moved = sum(float(d.abs().sum()) for d in ref_delta.values())
    assert moved > 0
    for mode, sb in (("shared", 64), ("shared", 4), ("repeated", 5)):
        stats, delta = _update(pol, seqs, adv, mode, sb)
        for k in ("loss", "kl", "clip_frac", "ratio_mean", "ratio_std", "ratio_max_dev", "policy_loss"):
            assert stats[k] == pytest.approx(ref_stats[k], rel=1e-3, abs=1e-6), (mode, sb, k)
        for n, d in delta.items():
            torch.testing.assert_close(d, ref_delta[n], atol=1e-5, rtol=1e-3, msg=f"{mode} score_batch={sb}: {n}")


def test_candidates_are_scored_at_their_sampling_temperature(setup):
    """At temperature T every scoring mode gives log softmax(logits / T) of each completion
    token (by hand from the model's logits), and the update at T is the same in every mode and
    differs from the one at T = 1."""
    from mobilevla.train.rollout import scoring_batch
    from mobilevla.train.scoring import row_chunks, score_all

    pol, seqs, adv = setup
    pol.eval()
    T = 0.5
    batch, pos = scoring_batch(pol.processor, seqs.examples, seqs.completion_ids, seqs.completion_mask, seqs.reasoning_mask)
    with torch.no_grad():
        logits = pol(batch, run_decoder=False, return_logits=True)["logits"]  # (M, L, V)
    hand = torch.zeros(seqs.completion_ids.shape)
    for j, l in seqs.completion_mask.nonzero().tolist():
        hand[j, l] = (logits[j, pos[j, l] - 1] / T).log_softmax(-1)[seqs.completion_ids[j, l]]
    at_one = score_all(pol, seqs, row_chunks(12, 4, "sequential", 0), "sequential")
    assert not torch.allclose(at_one, hand, atol=1e-3)  # the temperature changes the scores
    for mode, sb in (("sequential", 0), ("shared", 0), ("shared", 5), ("repeated", 5)):
        got = score_all(pol, seqs, row_chunks(12, 4, mode, sb), mode, temperature=T)
        torch.testing.assert_close(got, hand, atol=2e-5, rtol=1e-5, msg=f"{mode} score_batch={sb}")
    with pytest.raises(ValueError, match="logit_temperature must be positive"):
        score_all(pol, seqs, row_chunks(12, 4, "repeated", 0), "repeated", temperature=0.0)
    cold, cold_delta = _update(pol, seqs, adv, "sequential", temperature=T)
    warm, _ = _update(pol, seqs, adv, "sequential")
    assert cold["kl"] != pytest.approx(warm["kl"], rel=1e-2)
    shared, shared_delta = _update(pol, seqs, adv, "shared", temperature=T)
    for k in ("loss", "kl", "clip_frac", "ratio_std", "policy_loss"):
        assert shared[k] == pytest.approx(cold[k], rel=1e-3, abs=1e-6), k
    for n, d in shared_delta.items():
        torch.testing.assert_close(d, cold_delta[n], atol=1e-5, rtol=1e-3, msg=n)


def test_decoder_anchor_loss_by_hand():
    from mobilevla.train.grpo_math import decoder_anchor_loss

    v = torch.tensor([[0.5, 0.0, 0.2], [0.0, 0.0, 0.0]])
    logits = torch.tensor([[0.0, 0.0], [1.0, -1.0]])
    loss, stats = decoder_anchor_loss(v, logits, v.clone(), logits.clone())
    assert float(loss) == 0.0 and stats["anchor_beh_kl"] == 0.0
    ref_v = torch.tensor([[0.3, 0.1, -0.2], [0.0, 0.0, 0.0]])
    ref_logits = torch.tensor([[0.0, 0.0], [-1.0, 1.0]])
    loss, stats = decoder_anchor_loss(v, logits, ref_v, ref_logits, lambda_omega=0.5)
    # row 0: L1 0.2 + 0.1 + 0.5 * 0.4 = 0.5, KL 0; row 1: KL(p_ref || p) with p = (s, 1 - s), p_ref = (1 - s, s)
    s = torch.sigmoid(torch.tensor(2.0))
    kl1 = float((1 - s) * torch.log((1 - s) / s) + s * torch.log(s / (1 - s)))
    assert stats["anchor_loc"] == pytest.approx(0.25, abs=1e-6)
    assert stats["anchor_beh_kl"] == pytest.approx(kl1 / 2, rel=1e-5)
    assert float(loss) == pytest.approx(0.25 + kl1 / 2, rel=1e-5)


def test_decoder_anchor_pulls_the_decoder_actions_back_to_the_reference(setup):
    """With zero advantages and no KL the anchor is the whole loss: one step from a perturbed
    policy brings the frozen decoder's actions on the scored rows closer to pi_ref's, and moves
    only the backbone's trainable weights (the decoder stays frozen)."""
    from mobilevla.train.grpo import frozen_reference
    from mobilevla.train.grpo_math import decoder_anchor_loss
    from mobilevla.train.scoring import completion_logprobs_and_actions, grpo_update
    from mobilevla.train.sft import make_accelerator

    pol, seqs, _ = setup
    ref = frozen_reference(pol)
    model = copy.deepcopy(pol)
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in model.parameters():
            if p.requires_grad:
                p.add_(torch.randn(p.shape, generator=gen) * 0.05)

    def anchor_now():
        model.eval()
        with torch.no_grad():
            _, v, b = completion_logprobs_and_actions(model, seqs, 0, len(seqs))
            _, rv, rb = completion_logprobs_and_actions(ref, seqs, 0, len(seqs))
        return float(decoder_anchor_loss(v, b, rv, rb)[0])

    with torch.no_grad():
        _, v0, b0 = completion_logprobs_and_actions(ref, seqs, 0, len(seqs))
        _, v1, b1 = completion_logprobs_and_actions(copy.deepcopy(ref), seqs, 0, len(seqs))
    assert float(decoder_anchor_loss(v1, b1, v0, b0)[0]) == 0.0  # the same weights act the same
    before = anchor_now()
    assert before > 0
    g = load_config(overrides=MICRO + ["grpo.beta=0", "grpo.decoder_anchor=1.0", "grpo.epochs_per_batch=1",
                                        "grpo.max_grad_norm=0", "grpo.score_batch=5"]).grpo
    frozen = {n: p.detach().clone() for n, p in model.decoder.named_parameters()}
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    stats = grpo_update(model, ref, seqs, torch.zeros(len(seqs)), g, torch.optim.SGD(params, lr=0.002), make_accelerator(False), params)
    assert stats["anchor"] == pytest.approx(before, rel=1e-4)  # measured before the step, on the same rows
    assert {"anchor_beh_kl", "anchor_loc"} <= stats.keys()
    assert anchor_now() < before
    assert all(torch.equal(p, frozen[n]) for n, p in model.decoder.named_parameters())
    g0 = load_config(overrides=MICRO + ["grpo.beta=0", "grpo.epochs_per_batch=1", "grpo.max_grad_norm=0"]).grpo
    plain = copy.deepcopy(model)
    plain_params = [p for p in plain.parameters() if p.requires_grad]
    assert "anchor" not in grpo_update(plain, ref, seqs, torch.zeros(len(seqs)), g0,
                                       torch.optim.SGD(plain_params, lr=0.2), make_accelerator(False), plain_params)
