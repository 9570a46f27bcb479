"""Batched structured-output generation with a KV cache, in one lean loop.

Prefill once with ``inputs_embeds`` (observation tokens spliced in), then feed one token per
step with ``past_key_values``. Greedy or temperature / top-p sampling; each row stops at
``</answer>`` (or eos). As the loop goes it keeps, for every generated token, the backbone's
last-layer hidden state at that token's position (computed when the token is fed back), so the
action decoder needs no second forward pass; the observation states H_obs come from the prefill.
``lm_head`` is applied to the last position only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from .backbone import lm_parts
from .fastpath import FastLlama, decode_threads, fast_path_options, supports_fast_path
from .tokenizer import END_ANSWER, END_THINK, THINK, goal_claim_token_ids, single_token_id


@dataclass
class GenerationOutput:
    sequences: torch.Tensor  # (B, T) generated ids, pad after the stop
    texts: list[str]  # decoded generated text per row (up to and including the stop)
    token_mask: torch.Tensor  # (B, T) bool, valid generated tokens (stop included)
    token_logprobs: torch.Tensor  # (B, T) log p_theta(token | prefix) at temperature 1 (0 where invalid)
    reasoning_mask: torch.Tensor  # (B, T) bool, tokens strictly inside <think>...</think>
    hidden: torch.Tensor  # (B, T, d) last-layer state at each generated token (0 where not computed)
    obs_hidden: torch.Tensor  # (B, N_obs, d) last-layer states at the observation tokens (prefill)
    obs_mask: torch.Tensor  # (B, N_obs) bool (all True: every row has every observation slot)
    finished: torch.Tensor  # (B,) bool, stopped at </answer> (</think> with stop_after_reasoning) or eos before max_new_tokens
    prompt_lengths: torch.Tensor  # (B,) prompt tokens per row (without left padding)
    timing_ms: dict[str, float] = field(default_factory=dict)
    claims_floored: int = 0  # goal claims " in" written as " not" by the confidence floor (GoalClaimRule)


class StopSpec:
    """Stop sequences as token ids: ``</answer>`` as one id when the tokenizer has it, else its
    token sequence(s); eos always stops."""

    def __init__(self, tok):
        self.tok = tok
        self.eos = int(tok.eos_token_id)
        one = single_token_id(tok, END_ANSWER)
        self.single = one
        self.seqs: list[list[int]] = []
        if one is None:
            for variant in (END_ANSWER, " " + END_ANSWER):
                ids = list(tok(variant, add_special_tokens=False).input_ids)
                if ids and ids not in self.seqs:
                    self.seqs.append(ids)
        self.think = single_token_id(tok, THINK)
        self.end_think = single_token_id(tok, END_THINK)

    def hit(self, rows: list[list[int]], last: torch.Tensor, after_reasoning: bool = False) -> torch.Tensor:
        """(B,) bool: the row just produced a stop; ``after_reasoning``: ``</think>`` stops too."""
        hit = last == self.eos
        if after_reasoning:
            if self.end_think is not None:
                hit = hit | (last == self.end_think)
            else:
                hit = hit | torch.tensor([END_THINK in self.tok.decode(r[-8:]) for r in rows], dtype=torch.bool, device=last.device)
        if self.single is not None:
            return hit | (last == self.single)
        for b, r in enumerate(rows):
            if not hit[b] and any(len(r) >= len(s) and r[-len(s) :] == s for s in self.seqs):
                hit[b] = True
            elif not hit[b] and END_ANSWER in self.tok.decode(r[-8:]):
                hit[b] = True
        return hit

    def reasoning_mask(self, ids: list[int]) -> list[bool]:
        """True for tokens strictly inside the first <think> ... </think>."""
        if self.think is not None and self.end_think is not None:
            out, inside, done = [], False, False
            for t in ids:
                if t == self.think and not done and not inside:
                    inside = False if done else True
                    out.append(False)
                    continue
                if t == self.end_think and inside:
                    inside, done = False, True
                    out.append(False)
                    continue
                out.append(inside)
            return out
        # multi-token tags: locate them in the decoded text, map back by prefix lengths
        ends = [len(self.tok.decode(ids[: i + 1])) for i in range(len(ids))]
        text = self.tok.decode(ids)
        a, b = text.find(THINK), text.find(END_THINK)
        if a < 0 or b <= a:
            return [False] * len(ids)
        lo, hi = a + len(THINK), b
        starts = [0] + ends[:-1]
        return [s >= lo and e <= hi and e > s for s, e in zip(starts, ends)]


class GoalClaimRule:
    """A confidence floor on the reasoning's goal claim: after "The goal is", the token " in"
    (the goal is in view, on which the stop follows) is kept only when
    p(in) / (p(in) + p(not)) >= ``min_prob``; below it the row writes " not" instead.

    The template rationale decides the goal's visibility with that one token
    (``data.template_teacher``), so the floor acts on the decision itself and on nothing else;
    greedy decoding is the floor at 0.5 when " in" and " not" are the two likeliest tokens.
    ``min_prob`` 0 turns it off. Needs " goal", " is", " in" and " not" to be single tokens
    (the tiny tokenizer's BPE); otherwise ``ValueError``."""

    def __init__(self, tok, min_prob: float):
        if not 0.0 <= float(min_prob) < 1.0:
            raise ValueError(f"goal_claim_min_prob must be in [0, 1), got {min_prob}")
        self.min_prob = float(min_prob)
        self.goal, self.is_, self.yes, self.no = goal_claim_token_ids(tok)

    def apply(self, ids: torch.Tensor, t: int, logits: torch.Tensor, nxt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``ids`` (B, T) generated so far, ``t`` the step being chosen, ``logits`` (B, V), ``nxt``
        (B,) the chosen ids -> (ids to emit, (B,) bool rows whose " in" became " not")."""
        if t < 2:
            return nxt, torch.zeros_like(nxt, dtype=torch.bool)
        at = (ids[:, t - 2] == self.goal) & (ids[:, t - 1] == self.is_) & (nxt == self.yes)  # (B,)
        if not bool(at.any()):
            return nxt, at
        lp_yes, lp_no = logits[:, self.yes], logits[:, self.no]
        ratio = torch.sigmoid(lp_yes - lp_no)  # p(in) / (p(in) + p(not))
        swap = at & (ratio < self.min_prob)
        return torch.where(swap, self.no, nxt), swap


def _categorical(probs: torch.Tensor, generator) -> torch.Tensor:
    """One draw per row from unnormalised non-negative ``probs`` (B, V) -> (B,) ids.

    Inverse CDF: one uniform per row against the row's float64 cumulative sum (exact up to
    float64 rounding; zero-probability entries are never drawn). Same distribution as
    ``torch.multinomial(probs, 1)``, which on a CPU draws V exponentials per row (2.7 ms per
    step for 40 rows x 2048 tokens, more than the rest of the sampling step)."""
    cdf = probs.double().cumsum(-1)  # (B, V)
    u = torch.rand(probs.shape[0], 1, dtype=torch.float64, generator=generator, device=probs.device) * cdf[:, -1:]
    return torch.searchsorted(cdf, u, right=True)[:, 0].clamp_(max=probs.shape[-1] - 1)


def _sample(logits: torch.Tensor, temperature: float, top_p: float, generator) -> torch.Tensor:
    """(B, V) float logits -> (B,) ids."""
    if temperature <= 0:
        return logits.argmax(-1)
    probs = (logits / temperature).softmax(-1)
    if top_p < 1.0:
        sp, si = probs.sort(-1, descending=True)
        cum = sp.cumsum(-1)
        sp = torch.where(cum - sp > top_p, torch.zeros_like(sp), sp)  # keep the smallest nucleus
        pick = _categorical(sp, generator)  # (B,) in sorted order
        return si.gather(-1, pick[:, None])[:, 0]
    return _categorical(probs, generator)


@torch.no_grad()
def generate(
    lm,
    tok,
    inputs_embeds: torch.Tensor,  # (B, L, d), left-padded
    attention_mask: torch.Tensor,  # (B, L) 1 = token, 0 = left padding
    obs_positions: torch.Tensor,  # (B, L) bool, the observation-token slots
    *,
    max_new_tokens: int,
    sample: bool = False,
    temperature: float = 1.0,
    top_p: float = 1.0,
    generator: torch.Generator | None = None,
    stop: StopSpec | None = None,
    use_fast_path: bool = True,
    num_repeats: int = 1,
    fast_compile: bool | None = None,
    fast_dtype: torch.dtype | None = None,
    goal_claim_min_prob: float = 0.0,
    stop_after_reasoning: bool = False,
) -> GenerationOutput:
    """``goal_claim_min_prob`` > 0: the goal claim's confidence floor (``GoalClaimRule``).
    ``stop_after_reasoning``: each row stops at ``</think>`` (the answer is not written): the
    reasoning tokens and their states are the same as with the answer, because every token
    depends only on the tokens before it; for the action decoder, which reads those states only.
    ``num_repeats`` = N > 1: the B prompts are prefilled once and each is continued by N
    rows (output row b*N + j, as ``repeat_interleave``): the same result as generating from
    the prompts repeated N times, without N-fold prefill. ``fast_compile`` / ``fast_dtype``
    override the model's fast-path options (``fastpath.configure_fast_path``)."""
    stop = stop or StopSpec(tok)
    claim = GoalClaimRule(tok, goal_claim_min_prob) if goal_claim_min_prob > 0 else None
    base, body, head = lm_parts(lm)
    B0, L, d = inputs_embeds.shape
    N = int(num_repeats)
    if N < 1:
        raise ValueError(f"num_repeats must be >= 1, got {num_repeats}")
    B = B0 * N
    dev = inputs_embeds.device
    pad_id = int(tok.pad_token_id)
    t0 = time.perf_counter()
    am = attention_mask.to(torch.long)
    padded = bool((am == 0).any())
    pos = (am.cumsum(-1) - 1).clamp(min=0)  # (B0, L)
    fast = None
    if use_fast_path and supports_fast_path(base):
        opts = fast_path_options(base)
        comp = opts["compile"] if fast_compile is None else fast_compile
        cdt = fast_dtype if fast_dtype is not None else opts["dtype"]
        fast = FastLlama(base, B0, L + max_new_tokens, inputs_embeds.dtype, dev, compute_dtype=cdt, compiled=comp,
                         decode_threads=opts["decode_threads"])
        hs = fast.prefill(inputs_embeds, am, pos)  # (B0, L, d)
        fast.expand(N)
    else:
        out = body(inputs_embeds=inputs_embeds, attention_mask=am if padded else None, position_ids=pos, use_cache=True)
        hs, cache = out.last_hidden_state, out.past_key_values  # (B0, L, d)
        if N > 1:
            cache.batch_repeat_interleave(N)
    n_obs = int(obs_positions[0].sum())
    obs_hidden = hs[obs_positions.bool()].view(B0, n_obs, d)  # (B0, N_obs, d)
    logits = head(hs[:, -1]).float()  # (B0, V)
    if N > 1:
        obs_hidden, logits = obs_hidden.repeat_interleave(N, 0), logits.repeat_interleave(N, 0)
        am, pos = am.repeat_interleave(N, 0), pos.repeat_interleave(N, 0)
        attention_mask = attention_mask.repeat_interleave(N, 0)
    t1 = time.perf_counter()

    temp = temperature if sample else 0.0
    ids = torch.full((B, max_new_tokens), pad_id, dtype=torch.long, device=dev)
    lps = torch.zeros(B, max_new_tokens, device=dev)
    hidden = torch.zeros(B, max_new_tokens, d, dtype=hs.dtype, device=dev)
    valid = torch.zeros(B, max_new_tokens, dtype=torch.bool, device=dev)
    done = torch.zeros(B, dtype=torch.bool, device=dev)
    rows: list[list[int]] = [[] for _ in range(B)]
    next_pos = pos[:, -1] + 1  # (B,)
    T = 0
    any_done = False
    claims_floored = 0
    with decode_threads(fast, B):
        for t in range(max_new_tokens):
            nxt = _sample(logits, temp, top_p, generator)  # (B,)
            if claim is not None:
                nxt, swapped = claim.apply(ids, t, logits, nxt)
                claims_floored += int(swapped.sum())
            lp = logits.gather(-1, nxt[:, None])[:, 0] - logits.logsumexp(-1)  # (B,)
            if any_done:  # finished rows emit pad (few kernels saved while none has finished)
                nxt = torch.where(done, pad_id, nxt)
                lp = torch.where(done, 0.0, lp)
                valid[:, t] = ~done
            else:
                valid[:, t] = True
            ids[:, t], lps[:, t] = nxt, lp
            T = t + 1
            if stop.single is None or (stop_after_reasoning and stop.end_think is None):
                for b in range(B):
                    if not done[b]:
                        rows[b].append(int(nxt[b]))
            hit = stop.hit(rows, nxt, stop_after_reasoning)
            if any_done:
                hit &= ~done
            done |= hit
            any_done = bool(done.any())
            if (any_done and bool(done.all())) or t == max_new_tokens - 1:
                break
            if fast is not None:
                h, logits = fast.step(nxt, next_pos)  # (B, d), (B, V) fp32
            else:
                if padded:
                    am = torch.cat([am, torch.ones(B, 1, dtype=am.dtype, device=dev)], 1)
                o = body(input_ids=nxt[:, None], attention_mask=am if padded else None, position_ids=next_pos[:, None], cache=cache, use_cache=True)
                h = o.last_hidden_state[:, 0]  # (B, d)
                logits = head(h).float()
            hidden[:, t] = h
            next_pos = next_pos + 1
    t2 = time.perf_counter()

    ids, lps, hidden, valid = ids[:, :T], lps[:, :T], hidden[:, :T], valid[:, :T]
    seqs = [ids[b][valid[b]].tolist() for b in range(B)]
    texts = [tok.decode([i for i in s if i != stop.eos]) for s in seqs]
    rea = torch.zeros(B, T, dtype=torch.bool, device=dev)
    for b, s in enumerate(seqs):
        m = stop.reasoning_mask(s)
        if m:
            rea[b, : len(m)] = torch.tensor(m, dtype=torch.bool)
    return GenerationOutput(
        sequences=ids, texts=texts, token_mask=valid, token_logprobs=lps, reasoning_mask=rea,
        hidden=hidden, obs_hidden=obs_hidden, obs_mask=torch.ones(B, n_obs, dtype=torch.bool, device=dev),
        finished=done, prompt_lengths=attention_mask.sum(-1),
        timing_ms={"prefill": (t1 - t0) * 1e3, "generate": (t2 - t1) * 1e3},
        claims_floored=claims_floored,
    )
