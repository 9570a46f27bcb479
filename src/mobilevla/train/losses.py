"""Supervised loss terms of the paper's "Supervised Reasoning and Action Alignment" section.

Every function is a pure function of tensors, so each can be checked against hand-computed
values (tests/test_train_losses.py)::

    L_SFT = L_CoT + lambda_loc * m_loc * L_loc + lambda_beh * m_beh * L_beh
    L_CoT = -sum_l log p(y*_l | Z, y*_<l)          (we average over supervised tokens, see below)
    L_loc = |v - v*|_1 + lambda_omega * |omega - omega*|     (v = (Vx, Vy); lambda_omega = 0.5)
    L_beh = -log p(alpha* | h_beh)

Normalisation: the paper writes L_CoT as a sum over the L target tokens of one sample. Summed
losses make the learning rate depend on the answer length, so, like every Hugging Face causal
LM, we average the token NLL over all supervised tokens of the batch (``reduction="mean"``);
``reduction="sum"`` gives the paper's literal sum. The action terms are averaged over the
samples whose mask is 1 (a batch with no valid target contributes exactly 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F

IGNORE_INDEX = -100


def shift_for_causal_lm(logits: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Align next-token predictions with their targets.

    logits: (B, T, V) at positions 0..T-1; labels: (B, T) with IGNORE_INDEX where unsupervised.
    Returns logits (B, T-1, V) at positions 0..T-2 and labels (B, T-1) at positions 1..T-1.
    """
    if logits.shape[:2] != labels.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and labels {tuple(labels.shape)} disagree on (B, T)")
    return logits[:, :-1, :], labels[:, 1:]


def cot_loss(
    logits: torch.Tensor,
    labels: torch.Tensor,
    *,
    shift: bool = True,
    reduction: str = "mean",
    ignore_index: int = IGNORE_INDEX,
) -> torch.Tensor:
    """L_CoT: token cross-entropy over the supervised ``<think>``/``<answer>`` tokens.

    logits: (B, T, V); labels: (B, T) token ids, ``ignore_index`` on prompt/observation/padding.
    shift: the labels are the input ids (the usual HF convention) and must be shifted by one.
    reduction: "mean" over supervised tokens of the batch, or "sum" (the paper's literal form).
    A batch without any supervised token gives 0 (not NaN).
    """
    if shift:
        logits, labels = shift_for_causal_lm(logits, labels)
    flat_logits = logits.reshape(-1, logits.shape[-1]).float()  # (B*T, V)
    flat_labels = labels.reshape(-1)  # (B*T,)
    nll = F.cross_entropy(flat_logits, flat_labels, ignore_index=ignore_index, reduction="sum")
    if reduction == "sum":
        return nll
    if reduction != "mean":
        raise ValueError(f"reduction must be 'mean' or 'sum', got {reduction!r}")
    n = (flat_labels != ignore_index).sum()
    return nll / n.clamp(min=1)


def sequence_nll(
    logits: torch.Tensor, labels: torch.Tensor, *, shift: bool = True, ignore_index: int = IGNORE_INDEX
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sequence summed token NLL and supervised-token count.

    logits: (B, T, V); labels: (B, T). Returns nll (B,) and count (B,) (float).
    """
    if shift:
        logits, labels = shift_for_causal_lm(logits, labels)
    B, T, V = logits.shape
    tok = F.cross_entropy(
        logits.reshape(-1, V).float(), labels.reshape(-1), ignore_index=ignore_index, reduction="none"
    ).view(B, T)  # (B, T), 0 where ignored
    count = (labels != ignore_index).sum(-1).to(tok.dtype)  # (B,)
    return tok.sum(-1), count


def loc_loss_per_sample(pred: torch.Tensor, target: torch.Tensor, lambda_omega: float = 0.5) -> torch.Tensor:
    """L_loc for each sample: |Vx - Vx*| + |Vy - Vy*| + lambda_omega * |omega - omega*|.

    pred, target: (B, 3) as (Vx, Vy, omega) in m/s, m/s, rad/s. Returns (B,).
    """
    if pred.shape != target.shape or pred.shape[-1] != 3:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} must both be (B, 3)")
    err = (pred.float() - target.float()).abs()  # (B, 3)
    return err[:, 0] + err[:, 1] + lambda_omega * err[:, 2]


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` (B,) over the samples where ``mask`` (B,) is 1; 0 when none is."""
    m = mask.to(values.dtype)
    # where() keeps a NaN/inf from a masked-out (invalid) target out of the sum and its gradient.
    v = torch.where(m > 0, values, torch.zeros_like(values))
    return (v * m).sum() / m.sum().clamp(min=1.0)


def loc_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, lambda_omega: float = 0.5) -> torch.Tensor:
    """m_loc * L_loc averaged over the samples with a velocity target. pred, target: (B, 3); mask: (B,)."""
    target = torch.where(mask.bool().unsqueeze(-1), target, torch.zeros_like(target))  # drop invalid targets
    return masked_mean(loc_loss_per_sample(pred, target, lambda_omega), mask)


def beh_loss(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, class_weight: torch.Tensor | None = None) -> torch.Tensor:
    """m_beh * L_beh: behavior cross-entropy averaged over the samples with a behavior target.

    logits: (B, K) over the behavior vocabulary; target: (B,) class ids (any value where mask is 0).
    class_weight: optional (K,) per-class weights (not in the paper; ``sft.behavior_weighting``):
    the weighted mean sum_i w[t_i] ce_i / sum_i w[t_i] over the masked samples, as PyTorch's
    weighted cross-entropy. None: the paper's plain CE.
    """
    safe_target = torch.where(mask.bool(), target, torch.zeros_like(target))  # (B,)
    ce = F.cross_entropy(logits.float(), safe_target.long(), reduction="none")  # (B,)
    if class_weight is None:
        return masked_mean(ce, mask)
    w = class_weight.to(ce.device, ce.dtype)[safe_target.long()] * mask.to(ce.dtype)  # (B,)
    return (w * ce).sum() / w.sum().clamp(min=1e-12)


def balanced_class_weights(labels: Sequence[int], num_classes: int) -> torch.Tensor:
    """Inverse-frequency weights n / (k * n_c) over the k classes present (0 for absent ones)."""
    counts = torch.bincount(torch.as_tensor(list(labels), dtype=torch.long), minlength=num_classes).double()
    present = counts > 0
    w = torch.zeros(num_classes, dtype=torch.float64)
    if present.any():
        w[present] = counts.sum() / (present.sum() * counts[present])
    return w.float()


@dataclass
class SFTLossWeights:
    """The paper's weights: lambda_omega 0.5, lambda_loc (eta_loc) 1.0, lambda_beh (eta_beh) 1.0."""

    lambda_omega: float = 0.5
    lambda_loc: float = 1.0
    lambda_beh: float = 1.0
    behavior_class_weight: torch.Tensor | None = None  # (K,), ``sft.behavior_weighting=balanced``
    # ``sft.goal_claim_weight``: the weight of the goal claim's deciding token in L_CoT (1: plain
    # mean), and the tokenizer's (" goal", " is", " in", " not") ids that locate it
    # (``model.tokenizer.goal_claim_token_ids``)
    goal_claim_weight: float = 1.0
    goal_claim_ids: tuple[int, int, int, int] | None = None


def goal_claim_positions(labels: torch.Tensor, ids: tuple[int, int, int, int]) -> torch.Tensor:
    """(B, L) bool: the label positions of the goal claim's deciding token, " in" or " not"
    right after " goal", " is" (``model.tokenizer.goal_claim_token_ids``); labels: (B, L)."""
    goal, is_, yes, no = ids
    at = torch.zeros_like(labels, dtype=torch.bool)
    at[:, 2:] = (labels[:, :-2] == goal) & (labels[:, 1:-1] == is_) & ((labels[:, 2:] == yes) | (labels[:, 2:] == no))
    return at


def weighted_cot_loss(token_logprobs: torch.Tensor, labels: torch.Tensor, weights: SFTLossWeights) -> tuple[torch.Tensor, torch.Tensor | None]:
    """L_CoT with the goal claim's deciding token weighted ``weights.goal_claim_weight`` times:
    -(sum_i w_i log p_i) / n over the n supervised tokens (w_i = 1 elsewhere; all 1: the plain
    mean), and the claim tokens' own mean CE (None when the batch has none).
    token_logprobs: (B, L) log p of each label token (0 where unsupervised); labels: (B, L)."""
    sel = labels != IGNORE_INDEX
    sel[:, 0] = False  # position 0 is never a target (the causal shift)
    claim = goal_claim_positions(labels, weights.goal_claim_ids) & sel
    w = torch.where(claim, weights.goal_claim_weight, 1.0).to(token_logprobs.dtype)
    n = sel.sum().clamp(min=1)
    loss = -(token_logprobs * w * sel).sum() / n
    claim_ce = -(token_logprobs[claim]).mean() if bool(claim.any()) else None
    return loss, claim_ce


def sft_loss(
    lm_logits: torch.Tensor,
    labels: torch.Tensor,
    *,
    velocity_pred: torch.Tensor | None = None,
    velocity_target: torch.Tensor | None = None,
    loc_mask: torch.Tensor | None = None,
    behavior_logits: torch.Tensor | None = None,
    behavior_target: torch.Tensor | None = None,
    beh_mask: torch.Tensor | None = None,
    weights: SFTLossWeights = SFTLossWeights(),
    shift: bool = True,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L_SFT = L_CoT + lambda_loc * m_loc * L_loc + lambda_beh * m_beh * L_beh.

    Stage 1 passes only the LM pieces (no action terms); stage 2 passes the decoder outputs.
    lm_logits: (B, T, V); labels: (B, T); velocity_*: (B, 3); behavior_logits: (B, K);
    behavior_target: (B,); masks: (B,) in {0, 1}. Returns the loss and float components.
    """
    l_cot = cot_loss(lm_logits, labels, shift=shift)
    total = l_cot
    parts = {"loss_cot": float(l_cot.detach())}
    if velocity_pred is not None:
        if velocity_target is None or loc_mask is None:
            raise ValueError("velocity_pred needs velocity_target and loc_mask")
        l_loc = loc_loss(velocity_pred, velocity_target, loc_mask, weights.lambda_omega)
        total = total + weights.lambda_loc * l_loc
        parts["loss_loc"] = float(l_loc.detach())
    if behavior_logits is not None:
        if behavior_target is None or beh_mask is None:
            raise ValueError("behavior_logits needs behavior_target and beh_mask")
        l_beh = beh_loss(behavior_logits, behavior_target, beh_mask)
        total = total + weights.lambda_beh * l_beh
        parts["loss_beh"] = float(l_beh.detach())
    parts["loss"] = float(total.detach())
    return total, parts


__all__ = [
    "IGNORE_INDEX",
    "shift_for_causal_lm",
    "cot_loss",
    "sequence_nll",
    "loc_loss_per_sample",
    "masked_mean",
    "loc_loss",
    "beh_loss",
    "SFTLossWeights",
    "goal_claim_positions",
    "weighted_cot_loss",
    "sft_loss",
]
