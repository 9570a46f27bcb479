"""Teacher-forced scoring of sampled completions, and the GRPO update built on it.

Shapes: M completions, T = padded completion length, B = distinct prompts, G = group size
(rows b*G .. b*G+G-1 share prompt b, as ``Rollout`` groups them), d = hidden size.

Three ways to score the same rows (``GRPOConfig.scoring``), equal up to float rounding:

* ``shared`` (the default): each prompt is encoded (observations + prefill) once per forward
  pass and its key/value cache continued by the G completions of its group, in a few passes
  of similar completion lengths; gradients flow into the shared prompt states from all G.
  The GRPO analogue of the shared-prefill sampling in ``rollout.generate_candidates``.
* ``repeated``: every row carries its own copy of the prompt (``rollout.scoring_batch``), one
  batch through the model's ``forward``. Used for rows that share no prompt (closed-loop
  decision steps) and under several processes (the gradient all-reduce of a DDP-wrapped model
  hooks into its ``forward``).
* ``sequential``: one completion at a time, its forward and backward before the next (the
  gradient is accumulated), as the authors' code does it; the speed and equality reference.

``score_batch`` bounds the rows of one forward pass (memory); the loss of a chunk is weighted
by its share of the M rows, so any chunking gives the same gradient.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import torch
import torch.nn.functional as F

from .grpo_math import decoder_anchor_loss, grpo_loss, selective_log_softmax
from .rollout import gather_completion, scoring_batch

SCORING = ("shared", "repeated", "sequential")
LENGTH_BUCKETS = 4  # shared scoring: passes over the completions, grouped by length


@dataclass
class Sequences:
    """M sampled completions to re-score: row j is prompt ``examples[j]`` + completion j."""

    examples: list[dict[str, Any]]  # (M) prompt examples (processor encode output, no target)
    completion_ids: torch.Tensor  # (M, T) long, pad after the stop
    completion_mask: torch.Tensor  # (M, T) bool
    reasoning_mask: torch.Tensor  # (M, T) bool
    group_size: int = 1  # G: rows b*G .. b*G+G-1 share one prompt (1: no sharing)

    def __post_init__(self) -> None:
        M = len(self.examples)
        if self.completion_ids.shape[0] != M or self.completion_mask.shape != self.completion_ids.shape:
            raise ValueError(f"{M} prompts for completions {tuple(self.completion_ids.shape)} / mask {tuple(self.completion_mask.shape)}")
        if self.group_size < 1 or M % self.group_size:
            raise ValueError(f"{M} rows do not split into groups of {self.group_size}")

    def __len__(self) -> int:
        return len(self.examples)


def row_chunks(n: int, group_size: int, mode: str, score_batch: int) -> list[tuple[int, int]]:
    """``[(start, stop)]`` row ranges of the forward passes: one row each (``sequential``), or
    at most ``score_batch`` rows (0: all), whole groups only in ``shared`` mode."""
    if mode not in SCORING:
        raise ValueError(f"scoring must be one of {list(SCORING)}, got {mode!r}")
    if mode == "sequential":
        return [(j, j + 1) for j in range(n)]
    step = n if score_batch <= 0 else score_batch
    if mode == "shared":
        step = max(1, step // group_size) * group_size
    return [(s, min(s + step, n)) for s in range(0, n, step)]


def shared_prefix_logprobs(policy, prompts: Sequence[dict[str, Any]], completion_ids: torch.Tensor,
                           completion_mask: torch.Tensor, group_size: int, buckets: int = LENGTH_BUCKETS,
                           temperature: float = 1.0) -> torch.Tensor:
    """log pi(o_jl | prompt, o_j<l) with each of the B prompts run once for its G completions,
    pi = softmax(logits / temperature).

    prompts: B examples; completion_ids, completion_mask: (B*G, T). The completions continue
    the prompts' key/value cache in ``buckets`` passes of similar lengths (rows sorted by
    length, each pass as wide as its longest), so short completions are not padded to the
    longest one. Returns (B*G, T) float32, 0 where the mask is 0, differentiable in the
    policy's parameters (grad mode permitting)."""
    from transformers.cache_utils import DynamicCache

    from ..model.backbone import lm_parts

    G = int(group_size)
    _, body, head = lm_parts(policy.lm)
    dev = policy.device
    batch = policy.processor.collate(list(prompts), padding_side="left")
    embeds = policy.embed_inputs(batch)  # (B, P, d)
    am = batch["attention_mask"].to(dev).long()  # (B, P)
    pos = (am.cumsum(-1) - 1).clamp(min=0)  # left padding: the prompt's tokens at 0 .. p-1
    pre = body(inputs_embeds=embeds, attention_mask=am, position_ids=pos, use_cache=True)
    kv = [(layer.keys, layer.values) for layer in pre.cache.layers]  # each (B, H, P, d_h)
    last = pre.last_hidden_state[:, -1]  # (B, d): predicts each completion's first token
    ids_all = completion_ids.to(dev)  # (M, T)
    cm_all = completion_mask.to(dev).bool()
    M, T = ids_all.shape
    owner = torch.arange(len(prompts), device=dev).repeat_interleave(G)  # (M,) the prompt of each row
    lengths = cm_all.sum(-1)
    emb_layer = policy.lm.get_input_embeddings()
    out = torch.zeros(M, T, device=dev)
    for rows in torch.tensor_split(lengths.argsort(stable=True), min(max(1, buckets), M)):
        w = max(1, int(lengths[rows].max()))
        src, ids, cm = owner[rows], ids_all[rows, :w], cm_all[rows, :w]  # (m,), (m, w), (m, w)
        cache = DynamicCache(ddp_cache_data=[(k[src], v[src]) for k, v in kv])
        full_am = torch.cat([am[src], cm.long()], 1)  # (m, P + w)
        cpos = pos[src, -1:] + 1 + torch.arange(w, device=dev)  # (m, w)
        hs = body(inputs_embeds=emb_layer(ids), attention_mask=full_am, position_ids=cpos, cache=cache, use_cache=True).last_hidden_state
        h = torch.cat([last[src][:, None], hs[:, :-1]], 1)  # (m, w, d): the state one position before each token
        logp = selective_log_softmax(head(h[cm]), ids[cm], temperature)  # (n,)
        piece = torch.zeros(len(rows), T, dtype=logp.dtype, device=dev)
        piece[:, :w] = piece[:, :w].masked_scatter(cm, logp)
        out = out.index_copy(0, rows, piece)
    return out


def _chunk(seqs: Sequences, start: int, stop: int) -> tuple[torch.Tensor, torch.Tensor, int, int]:
    """Rows ``start .. stop - 1`` cut to this chunk's completion width w:
    ((m, w) ids, (m, w) mask, the padded width T, w)."""
    mask = seqs.completion_mask[start:stop]
    w = max(1, int(mask.sum(-1).max()))
    return seqs.completion_ids[start:stop, :w], mask[:, :w], mask.shape[1], w


def _repeated_pass(model, seqs: Sequences, start: int, stop: int, temperature: float = 1.0) -> tuple[torch.Tensor, dict[str, Any], dict[str, torch.Tensor]]:
    """Rows ``start .. stop - 1``, each with its own copy of the prompt, in one forward pass:
    ((m, T) log-probs at ``temperature``, 0 past each completion; the forward's output; its batch)."""
    ids, mask, T, w = _chunk(seqs, start, stop)
    policy = getattr(model, "module", model)
    batch, pos = scoring_batch(policy.processor, seqs.examples[start:stop], ids, mask, seqs.reasoning_mask[start:stop, :w])
    out = model(batch, run_decoder=False, logit_temperature=temperature)
    return F.pad(gather_completion(out["token_logprobs"], pos, mask), (0, T - w)), out, batch


def completion_logprobs(model, seqs: Sequences, start: int, stop: int, mode: str, temperature: float = 1.0) -> torch.Tensor:
    """(stop - start, T) log-probs of rows ``start .. stop - 1`` under ``model`` (a policy or its
    DDP wrapper) sampling at ``temperature``, scored the ``mode`` way; 0 past each completion."""
    if mode != "shared":
        return _repeated_pass(model, seqs, start, stop, temperature)[0]
    ids, mask, T, w = _chunk(seqs, start, stop)
    G = seqs.group_size
    lp = shared_prefix_logprobs(getattr(model, "module", model), seqs.examples[start:stop:G], ids, mask, G, temperature=temperature)
    return F.pad(lp, (0, T - w))


def completion_logprobs_and_actions(model, seqs: Sequences, start: int, stop: int, temperature: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rows ``start .. stop - 1`` scored the ``repeated`` way, with the decoder run on each
    row's teacher-forced states (H_obs and the completion's reasoning tokens, as it acts):
    ((m, T) log-probs at ``temperature``, (m, 3) velocity, (m, K) behavior logits)."""
    lp, out, batch = _repeated_pass(model, seqs, start, stop, temperature)
    policy = getattr(model, "module", model)
    dec = policy.decoder(*policy.decoder_inputs(out["hidden"], batch))
    return lp, dec.velocity.float(), dec.behavior_logits.float()


def score_all(model, seqs: Sequences, chunks: Sequence[tuple[int, int]], mode: str, temperature: float = 1.0) -> torch.Tensor:
    """(M, T) log-probs of every row at ``temperature``, without gradients."""
    with torch.no_grad():
        return torch.cat([completion_logprobs(model, seqs, a, b, mode, temperature) for a, b in chunks])


PG_TOKENS = ("all", "answer")  # grpo.pg_tokens


def policy_gradient_mask(seqs: Sequences, pg_tokens: str) -> torch.Tensor | None:
    """The completion tokens the advantage term acts on: None for ``all`` (the paper); for
    ``answer`` the completion tokens outside the rationale (not strictly inside
    <think>..</think>), (M, T) bool."""
    if pg_tokens not in PG_TOKENS:
        raise ValueError(f"unknown grpo.pg_tokens {pg_tokens!r}; expected one of {list(PG_TOKENS)}")
    if pg_tokens == "all":
        return None
    return seqs.completion_mask.bool() & ~seqs.reasoning_mask.bool()


def grpo_update(model, ref, seqs: Sequences, advantages: torch.Tensor, gcfg, optimizer, acc, params,
                scoring: str | None = None) -> dict[str, Any]:
    """``epochs_per_batch`` optimisation epochs of -J_GRPO on the M scored rows.

    advantages: (M,). pi_ref's log-probs are scored once; pi_old is the sampling policy,
    re-scored in eval mode when there is more than one epoch (else the detached current
    log-probs: ratio 1). All three are scored at the sampling temperature ``gcfg.temperature``
    (pi = softmax(logits / T), as TRL's GRPOTrainer; the same as raw logits at T = 1). Each
    epoch accumulates the gradient over the forward chunks, then takes one optimizer step.
    ``scoring`` overrides ``gcfg.scoring``."""
    mode = scoring or gcfg.scoring
    anchor = float(gcfg.decoder_anchor)
    if mode == "shared" and (acc.num_processes > 1 or seqs.group_size == 1 or anchor > 0):
        mode = "repeated"  # the DDP wrapper's forward carries the gradient sync; nothing to share; the anchor's decoder pass
    M = len(seqs)
    temp = float(gcfg.temperature)
    chunks = row_chunks(M, seqs.group_size, mode, gcfg.score_batch)
    mask = seqs.completion_mask
    pg_mask = policy_gradient_mask(seqs, gcfg.pg_tokens)  # None: every completion token
    ref_logp, ref_act = None, None
    if anchor > 0:
        if ref is None:
            raise ValueError("grpo.decoder_anchor > 0 needs the frozen reference policy")
        with torch.no_grad():
            scored = [completion_logprobs_and_actions(ref, seqs, a, b, temp) for a, b in chunks]
        ref_logp = torch.cat([s[0] for s in scored]) if gcfg.beta != 0.0 else None
        ref_act = [(s[1], s[2]) for s in scored]
    elif gcfg.beta != 0.0:
        ref_logp = score_all(ref, seqs, chunks, mode, temp)
    old_logp = None
    if gcfg.epochs_per_batch > 1:  # pi_old: the policy that sampled, re-scored by teacher forcing
        was_training = model.training
        model.eval()  # as it sampled: no dropout noise in the ratio
        old_logp = score_all(model, seqs, chunks, mode, temp)
        model.train(was_training)
    stats: dict[str, Any] = {}
    clip_fracs = []
    for _ in range(gcfg.epochs_per_batch):
        optimizer.zero_grad(set_to_none=True)
        parts, anchor_parts = [], []
        for c, (a, b) in enumerate(chunks):
            with acc.autocast():
                if ref_act is not None:
                    lp, vel, beh = completion_logprobs_and_actions(model, seqs, a, b, temp)  # (m, T), (m, 3), (m, K)
                else:
                    lp = completion_logprobs(model, seqs, a, b, mode, temp)  # (m, T)
                old = lp.detach() if old_logp is None else old_logp[a:b].to(lp.device)
                ref_c = ref_logp[a:b].to(lp.device) if ref_logp is not None else None
                loss_c, _ = grpo_loss(lp, old, ref_c, advantages[a:b].to(lp.device), mask[a:b].to(lp.device),
                                      clip_eps=gcfg.clip_eps, beta=gcfg.beta,
                                      pg_mask=None if pg_mask is None else pg_mask[a:b].to(lp.device))
                if ref_act is not None:
                    rv, rb = ref_act[c]
                    anchor_c, astats = decoder_anchor_loss(vel, beh, rv.to(vel.device), rb.to(beh.device))
                    loss_c = loss_c + anchor * anchor_c
                    anchor_parts.append((b - a, astats))
            acc.backward(loss_c * ((b - a) / M))  # chunks weighted by their rows: the gradient of the M-row loss
            parts.append(lp.detach())
        logp = torch.cat(parts)  # (M, T)
        old = logp if old_logp is None else old_logp.to(logp.device)
        loss, stats = grpo_loss(logp, old, ref_logp.to(logp.device) if ref_logp is not None else None,
                                advantages.to(logp.device), mask.to(logp.device), clip_eps=gcfg.clip_eps, beta=gcfg.beta,
                                pg_mask=None if pg_mask is None else pg_mask.to(logp.device))
        if gcfg.max_grad_norm > 0:
            stats["grad_norm"] = float(acc.clip_grad_norm_(params, gcfg.max_grad_norm))
        optimizer.step()
        clip_fracs.append(stats["clip_frac"])
        if anchor_parts:  # the row-weighted mean over the chunks
            stats.update({key: sum(n * st[key] for n, st in anchor_parts) / M for key in ("anchor", "anchor_beh_kl", "anchor_loc")})
        with torch.no_grad():  # how far pi_theta has moved from pi_old on this batch (0 in the first epoch)
            m = mask.to(logp.device).bool()
            ratio = (logp - old)[m].exp()
            stats["ratio_std"] = float(ratio.std()) if ratio.numel() > 1 else 0.0
            stats["ratio_max_dev"] = float((ratio - 1).abs().max()) if ratio.numel() else 0.0
    stats["loss"] = float(loss)
    stats["clip_frac_max"] = max(clip_fracs)
    stats["scored_rows"] = M
    return stats


__all__ = ["SCORING", "LENGTH_BUCKETS", "Sequences", "row_chunks", "shared_prefix_logprobs", "completion_logprobs", "completion_logprobs_and_actions", "score_all", "grpo_update"]
