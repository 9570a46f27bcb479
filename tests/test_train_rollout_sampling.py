"""GRPO candidate sampling: the shared-prefill path (each input encoded and prefilled once, its
KV cache repeated N times) against the prompts repeated N times, with the same generator."""

import pytest
import torch

from mobilevla.config import load_config
from mobilevla.train.toydata import corpus, make_toy_dataset

MICRO = [
    "model.hidden_size=64", "model.num_layers=2", "model.num_heads=2", "model.intermediate_size=128",
    "model.vocab_size=400", "model.image_size=32", "model.rgb_frames=1", "model.rgb_tokens=4",
    "model.depth_tokens=2", "model.point_tokens=2", "model.num_points=64", "model.max_seq_len=192",
]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from mobilevla.model import MobileVLAPolicy
    from mobilevla.train.data import EncodedDataset, load_stage_records

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    toy = make_toy_dataset(tmp_path_factory.mktemp("toy"), per_family=2, image_size=32)
    pol = MobileVLAPolicy.build(load_config(overrides=MICRO), corpus=corpus())
    ds = EncodedDataset(load_stage_records([toy["step"]], "grpo"), pol.processor, with_target=False)
    yield pol, [ds[0], ds[3], ds[7]]
    torch.set_num_threads(threads)


@pytest.mark.parametrize("action_source", ["decoder", "parsing"])
def test_shared_prefill_candidates_equal_repeated_prompts(setup, action_source):
    from mobilevla.train.rollout import generate_candidates

    pol, exs = setup
    pol.train()  # generate_candidates switches to eval and back
    out = {}
    for shared in (True, False):
        out[shared] = generate_candidates(pol, exs, 4, max_new_tokens=20, temperature=1.3, generator=torch.Generator().manual_seed(0),
                                          shared_prefill=shared, action_source=action_source)
    assert pol.training
    (a, va, ba), (b, vb, bb) = out[True], out[False]
    assert a["sequences"].shape[0] == 12
    assert torch.equal(a["sequences"], b["sequences"]) and a["texts"] == b["texts"]
    assert torch.equal(a["token_mask"], b["token_mask"]) and torch.equal(a["reasoning_mask"], b["reasoning_mask"])
    torch.testing.assert_close(a["token_logprobs"], b["token_logprobs"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a["hidden"], b["hidden"], atol=1e-5, rtol=1e-5)
    assert ba == bb
    if action_source == "decoder":
        torch.testing.assert_close(torch.tensor(va), torch.tensor(vb), atol=1e-5, rtol=1e-5)
    assert set(a["timing_ms"]) >= {"encode", "prefill", "generate"}


def test_shared_prefill_rollout_logprobs_match_teacher_forcing(setup):
    """The shared-prefill rollout is what the GRPO ratio expects: teacher-forced log-probs of
    its candidates equal the sampling-time ones."""
    from mobilevla.train.rewards import RewardConfig
    from mobilevla.train.rollout import gather_completion, make_rollout, scoring_batch

    pol, exs = setup
    r = make_rollout(pol, exs, RewardConfig(), 4, max_new_tokens=12, generator=torch.Generator().manual_seed(2))
    assert r.completion_ids.shape[0] == 12 and r.rewards.shape == (12,)
    batch, pos = scoring_batch(pol.processor, r.examples, r.completion_ids, r.completion_mask, r.reasoning_mask)
    with torch.no_grad():
        lp = gather_completion(pol(batch, run_decoder=False)["token_logprobs"], pos, r.completion_mask)
    torch.testing.assert_close(lp, r.gen_logprobs * r.completion_mask, atol=2e-4, rtol=1e-4)
