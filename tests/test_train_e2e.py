"""Done-when: a tiny SFT then GRPO run on a fixed small dataset whose training loss falls and
whose mean reward rises (real micro-sized tiny model, real files, no mocks)."""

import pytest
import torch

from mobilevla.config import load_config
from mobilevla.train.toydata import corpus, make_toy_dataset

from test_train_loops import MICRO  # noqa: E402  (same micro-sized tiny preset)


@pytest.mark.slow
def test_sft_then_grpo_loss_falls_and_reward_rises(tmp_path):
    from mobilevla.train.data import EncodedDataset, load_stage_records
    from mobilevla.train.grpo import reward_config, train_grpo
    from mobilevla.train.rollout import evaluate_rewards
    from mobilevla.train.sft import train_sft

    torch.set_num_threads(1)
    toy = make_toy_dataset(tmp_path / "toy", per_family=2, image_size=32)
    cfg = load_config(overrides=MICRO + ["sft.batch_size=6", "sft.max_steps=120", "sft.log_every=10", "sft.lr=3e-3", "sft.save_every=1000"])
    sft = train_sft(cfg, [toy["step"]], tmp_path / "sft", stage="action", corpus=corpus())
    first, last = sft.history[0], sft.history[-1]
    assert last["loss"] < 0.5 * first["loss"], (first, last)
    assert last["loss_loc"] < first["loss_loc"] and last["loss_beh"] < first["loss_beh"]

    gcfg = load_config(overrides=MICRO + ["grpo.steps=80", "grpo.lr=2e-4", "grpo.max_new_tokens=64", "grpo.epochs_per_batch=2", "grpo.save_every=0"])
    pol = sft.policy
    ds = EncodedDataset(load_stage_records([toy["step"]], "grpo"), pol.processor, with_target=False)
    exs = [ds[i] for i in range(len(ds))]
    rc = reward_config(gcfg.grpo)
    before = evaluate_rewards(pol, exs, rc, 16, seed=123, max_new_tokens=64)
    grpo = train_grpo(gcfg, [toy["step"]], tmp_path / "grpo", init=sft.final)
    after = evaluate_rewards(grpo.policy, exs, rc, 16, seed=123, max_new_tokens=64)
    print(before, after)
    assert after["reward"] > before["reward"] + 0.02, (before, after)
    assert all(h["kl"] >= 0 for h in grpo.history)
    assert max(h["clip_frac"] for h in grpo.history) > 0  # two epochs per batch: clipping acts
