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


def _update(pol, seqs, adv, mode, score_batch=64, epochs=2):
    from mobilevla.train.grpo import frozen_reference
    from mobilevla.train.scoring import grpo_update
    from mobilevla.train.sft import make_accelerator

    g = load_config(overrides=MICRO + [f"grpo.epochs_per_batch={epochs}", "grpo.max_grad_norm=0", "grpo.beta=0.04",
                                        f"grpo.score_batch={score_batch}", f"grpo.scoring={mode}"]).grpo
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
