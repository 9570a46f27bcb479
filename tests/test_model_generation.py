"""Generation paths against their references: the eager fast path vs the Hugging Face forward,
the compiled decode step vs the eager one (and its fallback), the bf16 option, shared
prefill (num_repeats) vs repeated prompts, and the categorical sampler's distribution."""

import warnings

import numpy as np
import pytest
import torch

from mobilevla.config import load_config
from mobilevla.model import MobileVLAPolicy
from mobilevla.model import fastpath
from mobilevla.model.backbone import lm_parts
from mobilevla.model.generation import _categorical, generate
from mobilevla.types import Observation

SMALL = ["model.hidden_size=64", "model.num_layers=2", "model.num_heads=4", "model.num_kv_heads=2", "model.intermediate_size=128",
         "model.vocab_size=400", "model.image_size=32", "model.rgb_frames=1", "model.rgb_tokens=4", "model.depth_tokens=2",
         "model.point_tokens=2", "model.num_points=64", "model.max_seq_len=192"]
INSTR = ["Walk to the chair next to the sofa and stop.", "Go.", "Turn left at the door, then go straight into the kitchen."]


class NeverStop:
    """Every row generates exactly max_new_tokens."""

    def __init__(self, real):
        self.single, self.eos, self.seqs, self.tok = -1, -1, [], real.tok
        self.reasoning_mask = real.reasoning_mask

    def hit(self, rows, last, after_reasoning=False):
        return torch.zeros_like(last, dtype=torch.bool)


def _obs(seed):
    r = np.random.default_rng(seed)
    return Observation(rgb=r.integers(0, 255, (1, 32, 32, 3), dtype=np.uint8), depth=(r.random((1, 32, 32)) * 5).astype(np.float32),
                       points=r.normal(size=(64, 3)).astype(np.float32))


@pytest.fixture(scope="module")
def setup():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    pol = MobileVLAPolicy.build(load_config("tiny", overrides=SMALL), corpus=INSTR)
    pol.eval()
    p = pol.processor
    batch = p.collate([p.encode(_obs(i), s) for i, s in enumerate(INSTR)], padding_side="left")  # left-padded rows
    with torch.no_grad():
        emb = pol.embed_inputs(batch)
    yield pol, batch, emb
    torch.set_num_threads(threads)


def _gen(pol, batch, emb, **kw):
    kw.setdefault("max_new_tokens", 16)
    kw.setdefault("stop", NeverStop(pol.stop))
    return generate(pol.lm, pol.tokenizer, emb, batch["attention_mask"], batch["token_type"] > 0, **kw)


def _assert_same(a, b, atol=1e-4):
    assert torch.equal(a.sequences, b.sequences)
    assert torch.equal(a.token_mask, b.token_mask)
    torch.testing.assert_close(a.token_logprobs, b.token_logprobs, atol=atol, rtol=1e-4)
    torch.testing.assert_close(a.hidden, b.hidden, atol=atol, rtol=1e-4)
    torch.testing.assert_close(a.obs_hidden, b.obs_hidden, atol=atol, rtol=1e-4)


def test_eager_fast_path_equals_huggingface_with_gqa_and_padding(setup):
    pol, batch, emb = setup
    assert (batch["attention_mask"] == 0).any()  # the rows really are padded
    with torch.no_grad():
        fast = _gen(pol, batch, emb)
        hf = _gen(pol, batch, emb, use_fast_path=False)
    _assert_same(fast, hf)


@pytest.mark.parametrize("fast", [True, False])
def test_shared_prefill_equals_repeated_prompts(setup, fast):
    """num_repeats=N (prefill once, cache repeated) = the prompts repeated N times, sampled
    with the same generator: same tokens, log-probs, states."""
    pol, batch, emb = setup
    N = 3
    rep = {k: v.repeat_interleave(N, 0) for k, v in batch.items() if torch.is_tensor(v)}
    kw = dict(sample=True, temperature=1.3, top_p=0.9, max_new_tokens=12, use_fast_path=fast)
    with torch.no_grad():
        shared = _gen(pol, batch, emb, num_repeats=N, generator=torch.Generator().manual_seed(5), **kw)
        full = _gen(pol, rep, emb.repeat_interleave(N, 0), generator=torch.Generator().manual_seed(5), **kw)
    assert shared.sequences.shape[0] == len(INSTR) * N
    _assert_same(shared, full)
    assert torch.equal(shared.prompt_lengths, full.prompt_lengths)
    # the candidates of one prompt differ (they are samples, not copies)
    assert not torch.equal(shared.sequences[0], shared.sequences[1]) or not torch.equal(shared.sequences[1], shared.sequences[2])


def test_shared_prefill_with_real_stop(setup):
    pol, batch, emb = setup
    rep = {k: v.repeat_interleave(2, 0) for k, v in batch.items() if torch.is_tensor(v)}
    with torch.no_grad():
        a = _gen(pol, batch, emb, num_repeats=2, sample=True, stop=pol.stop, max_new_tokens=30, generator=torch.Generator().manual_seed(1))
        b = _gen(pol, rep, emb.repeat_interleave(2, 0), sample=True, stop=pol.stop, max_new_tokens=30, generator=torch.Generator().manual_seed(1))
    _assert_same(a, b)
    assert a.texts == b.texts and torch.equal(a.finished, b.finished) and torch.equal(a.reasoning_mask, b.reasoning_mask)


@pytest.mark.slow
def test_compiled_step_equals_eager(setup):
    """torch.compile of the decode step (static bucketed cache, attention over the whole cache
    with a mask): the same tokens and states as the eager fast path, and no silent fallback."""
    pol, batch, emb = setup
    base, _, _ = lm_parts(pol.lm)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # a fallback warns: fail instead
        eager = _gen(pol, batch, emb, max_new_tokens=20)
        comp = _gen(pol, batch, emb, max_new_tokens=20, fast_compile=True)
        f = fastpath.FastLlama(base, 1, 40, torch.float32, "cpu", compiled=True)
        assert f.max_len % fastpath.CACHE_BUCKET == 0
        am = torch.ones(1, 10, dtype=torch.long)
        f.prefill(emb[-1:, -10:], am, torch.arange(10)[None])
        f.step(torch.tensor([3]), torch.tensor([10]))
        assert f.compiled and f.len == 11
    _assert_same(comp, eager)


def test_compile_failure_falls_back_to_eager(setup, monkeypatch):
    pol, batch, emb = setup
    base, _, _ = lm_parts(pol.lm)

    def broken(*a, **k):
        raise RuntimeError("no compiler here")

    monkeypatch.setitem(fastpath._COMPILED, "fn", broken)
    try:
        with torch.no_grad():
            eager = _gen(pol, batch, emb)
            with pytest.warns(UserWarning, match="compiled decode step failed"):
                comp = _gen(pol, batch, emb, fast_compile=True)
        _assert_same(comp, eager, atol=0)
        assert getattr(base, "_mobilevla_compile_failed", False)
    finally:
        object.__setattr__(base, "_mobilevla_compile_failed", False)


def test_configure_fast_path_and_bf16_option(setup):
    pol, batch, emb = setup
    base, _, _ = lm_parts(pol.lm)
    with torch.no_grad():
        ref = _gen(pol, batch, emb)
        try:
            assert fastpath.configure_fast_path(pol.lm, dtype="bfloat16") == {"compile": False, "dtype": torch.bfloat16, "decode_threads": None}
            bf = _gen(pol, batch, emb)
        finally:
            fastpath.configure_fast_path(pol.lm, dtype=torch.float32)
        again = _gen(pol, batch, emb)
    _assert_same(again, ref, atol=0)  # the fp32 setting is the default path again
    assert bf.hidden.dtype == torch.float32 and bf.obs_hidden.dtype == torch.float32
    # bf16 is close, not equal: the prefill states agree to bf16 precision
    rel = (bf.obs_hidden - ref.obs_hidden).norm() / ref.obs_hidden.norm()
    assert 0 < float(rel) < 0.05
    assert base._mobilevla_fused.keys() == {torch.float32, torch.bfloat16}


def test_categorical_sampler_distribution():
    p = torch.tensor([[0.5, 0.0, 0.2, 0.3, 0.0], [0.0, 0.0, 0.0, 1.0, 0.0]]).repeat(20000, 1)
    ids = _categorical(p * 3.0, torch.Generator().manual_seed(0))  # unnormalised is fine
    again = _categorical(p * 3.0, torch.Generator().manual_seed(0))
    assert torch.equal(ids, again)
    a, b = ids[0::2], ids[1::2]
    assert (b == 3).all()  # a one-hot row always gives its token
    freq = torch.bincount(a, minlength=5).double() / a.numel()
    assert freq[1] == 0 and freq[4] == 0  # zero-probability tokens are never drawn
    sd = (p[0].double() * (1 - p[0].double()) / a.numel()).sqrt()
    assert ((freq - p[0].double()).abs() <= 4 * sd + 1e-12).all(), freq


def test_single_row_decode_runs_on_one_thread_with_the_same_result(setup, monkeypatch):
    """decode_threads (auto): the one-token steps of a batch-1 CPU generation run on 1 intra-op
    thread, the prefill and the caller keep theirs, and the tokens and states are the same as
    with the caller's thread count (0) or with a multi-row batch (which keeps its threads)."""
    pol, batch, emb = setup
    seen = []
    step = fastpath.FastLlama.step

    def spy(self, *a, **k):
        seen.append(torch.get_num_threads())
        return step(self, *a, **k)

    monkeypatch.setattr(fastpath.FastLlama, "step", spy)
    one = {k: v[1:2] for k, v in batch.items() if torch.is_tensor(v)}  # row 1 alone, no padding
    torch.set_num_threads(2)
    try:
        with torch.no_grad():
            auto = _gen(pol, one, emb[1:2])
            auto_threads, seen[:] = list(seen), []
            assert torch.get_num_threads() == 2  # restored
            fastpath.configure_fast_path(pol.lm, decode_threads=0)
            kept = _gen(pol, one, emb[1:2])
            kept_threads, seen[:] = list(seen), []
            getattr(lm_parts(pol.lm)[0], fastpath._OPTS_ATTR).pop("decode_threads")  # back to auto
            _gen(pol, batch, emb)
            multi_threads = list(seen)
    finally:
        opts = getattr(lm_parts(pol.lm)[0], fastpath._OPTS_ATTR)
        opts.pop("decode_threads", None)
        torch.set_num_threads(1)
    assert set(auto_threads) == {1} and set(kept_threads) == {2} and set(multi_threads) == {2}
    assert torch.equal(auto.sequences, kept.sequences) and torch.allclose(auto.hidden, kept.hidden, atol=1e-5)
    with pytest.raises(ValueError, match="decode_threads"):
        fastpath.configure_fast_path(pol.lm, decode_threads=-1)


def _claim_model(share_in: float, steps: int = 80):
    """A tiny LM taught a single sentence with both endings: "The goal is in view." in
    ``share_in`` of the training rows, "The goal is not in view." in the others."""
    torch.manual_seed(0)
    corpus = ["The goal is in view.", "The goal is not in view."] * 20
    pol = MobileVLAPolicy.build(load_config("tiny", overrides=SMALL), corpus=corpus)
    tok, lm = pol.tokenizer, pol.lm
    n_in = round(10 * share_in)
    rows = [tok(s, add_special_tokens=False).input_ids for s in [corpus[0]] * n_in + [corpus[1]] * (10 - n_in)]
    width = max(map(len, rows))
    ids = torch.tensor([[tok.bos_token_id, *r] + [tok.pad_token_id] * (width - len(r)) for r in rows])
    labels = ids.masked_fill(ids == tok.pad_token_id, -100)
    opt = torch.optim.Adam(lm.parameters(), lr=3e-3)
    lm.train()
    for _ in range(steps):
        loss = lm(input_ids=ids, labels=labels).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    lm.eval()
    return pol


def _continue(pol, prompt: str, **kw):
    tok = pol.tokenizer
    ids = torch.tensor([[tok.bos_token_id, *tok(prompt, add_special_tokens=False).input_ids]])
    with torch.no_grad():
        emb = pol.lm.get_input_embeddings()(ids)
        g = generate(pol.lm, tok, emb, torch.ones_like(ids), torch.zeros_like(ids, dtype=torch.bool), max_new_tokens=5,
                     stop=NeverStop(pol.stop), **kw)
    return g


def test_goal_claim_floor_turns_an_unsure_claim_into_not_in_view():
    from mobilevla.model.generation import GoalClaimRule

    pol = _claim_model(share_in=0.6)  # taught "in" 6 times in 10: p(in) / (p(in) + p(not)) about 0.6
    tok = pol.tokenizer
    rule = GoalClaimRule(tok, 0.5)
    plain = _continue(pol, "The")
    words = [tok.decode([i]) for i in plain.sequences[0].tolist()]
    assert words[:3] == [" goal", " is", " in"], words  # greedy claims the goal
    with torch.no_grad():  # the claim's own probability ratio, read off the model at " is"
        ids = torch.tensor([[tok.bos_token_id, *tok("The goal is", add_special_tokens=False).input_ids]])
        logits = pol.lm(input_ids=ids).logits[0, -1]
    ratio = float(torch.sigmoid(logits[rule.yes] - logits[rule.no]))
    assert 0.5 < ratio < 0.9, ratio
    below = _continue(pol, "The", goal_claim_min_prob=min(0.95, ratio + 0.05))
    assert [tok.decode([i]) for i in below.sequences[0, :3].tolist()] == [" goal", " is", " not"]
    assert below.claims_floored == 1
    assert below.token_logprobs[0, 2] == pytest.approx(float(logits.log_softmax(-1)[rule.no]), abs=1e-4)  # the emitted token's
    above = _continue(pol, "The", goal_claim_min_prob=ratio - 0.05)
    assert torch.equal(above.sequences, plain.sequences) and above.claims_floored == 0


def test_goal_claim_floor_rejects_bad_values_and_split_words():
    from mobilevla.model.generation import GoalClaimRule

    pol = _claim_model(share_in=0.5, steps=0)
    for bad in (-0.1, 1.0, 2.0):
        with pytest.raises(ValueError, match="goal_claim_min_prob must be in"):
            GoalClaimRule(pol.tokenizer, bad)

    class Splitting:  # a tokenizer that spells " goal" in two pieces
        def __call__(self, text, add_special_tokens=False):
            class R:
                input_ids = [1, 2] if text == " goal" else [3]
            return R()

    with pytest.raises(ValueError, match="needs ' goal' as one token"):
        GoalClaimRule(Splitting(), 0.7)
