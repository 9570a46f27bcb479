"""Supervised fine-tuning, both stages of the paper's "Supervised Reasoning and Action Alignment".

* ``stage="long"``   (policy stage ``long_sft``): episode + nav records, loss L_CoT.
* ``stage="action"`` (policy stage ``action_sft``): step records, loss
  L_CoT + lambda_loc m_loc L_loc + lambda_beh m_beh L_beh, the action decoder trained jointly.

What trains follows ``MobileVLAPolicy.set_stage``: projectors, modality embeddings and the
backbone (LoRA adapters only, with LoRA on), plus the decoder in stage 2. Encoders are frozen
in the full preset (``model.freeze_encoders``), as in the paper; the tiny preset trains its
small encoders too, because they start from random weights.

One code path for one CPU process and ``accelerate launch`` on several GPUs: the data order
is a pure function of (seed, epoch), each process takes every world-th batch, gradients are
synchronised at the optimizer step only, and process 0 logs and writes checkpoints.
"""

from __future__ import annotations

import math
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import torch

from .data import EncodedDataset, load_stage_records, phase_change_records
from .losses import SFTLossWeights, balanced_class_weights, beh_loss, loc_loss, weighted_cot_loss
from .loop_utils import (
    EpochBatches,
    RunLogger,
    build_optimizer,
    build_scheduler,
    iterate_forever,
    next_position,
    progress_bar,
    ensure_final_free,
    save_final,
    latest_checkpoint,
    load_train_state,
    model_dir,
    save_checkpoint,
)

SFT_STAGES = {"long": "long_sft", "action": "action_sft"}


@dataclass
class SFTResult:
    out_dir: Path
    final: Path | None  # the policy checkpoint (save_pretrained) written at the end
    steps: int
    history: list[dict[str, Any]] = field(default_factory=list)  # logged rows
    policy: Any = None


def make_accelerator(bf16: bool):
    """Accelerate: GPUs under ``accelerate launch``, else one CPU process. bf16 autocast when asked."""
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState

    # Accelerate keeps one global state per process; a second run in the same process (SFT in
    # fp32, then GRPO in bf16) must reset it. The distributed (partial) state is kept.
    AcceleratorState._reset_state(reset_partial_state=False)
    return Accelerator(mixed_precision="bf16" if bf16 else "no", cpu=not torch.cuda.is_available())


def load_policy(cfg, init: str | os.PathLike | None, corpus_texts: Sequence[str] | None):
    """A policy from ``init`` (a policy checkpoint or a training checkpoint) or a fresh build."""
    from ..model import MobileVLAPolicy

    if init is not None:
        return MobileVLAPolicy.from_pretrained(model_dir(init))
    return MobileVLAPolicy.build(cfg, corpus=list(corpus_texts) if corpus_texts else None)


def _corpus(records) -> list[str]:
    out = []
    for sr in records:
        out += [sr.record.instruction, sr.record.output]
    return out


def sft_step_loss(policy_out: dict[str, Any], batch: dict[str, Any], weights: SFTLossWeights, with_actions: bool):
    """L_SFT from the model's teacher-forced outputs (the action terms via ``train.losses``)."""
    total = policy_out["loss_cot"]
    parts = {"loss_cot": float(total.detach())}
    if weights.goal_claim_ids is not None and weights.goal_claim_weight != 1.0:
        total, claim_ce = weighted_cot_loss(policy_out["token_logprobs"], batch["labels"].to(total.device), weights)
        parts["loss_cot_weighted"] = float(total.detach())
        if claim_ce is not None:
            parts["loss_claim"] = float(claim_ce.detach())
    if with_actions and "velocity" in policy_out:
        dev = policy_out["velocity"].device
        l_loc = loc_loss(policy_out["velocity"], batch["velocity"].to(dev), batch["loc_mask"].to(dev), weights.lambda_omega)
        l_beh = beh_loss(policy_out["behavior_logits"], batch["behavior"].to(dev), batch["beh_mask"].to(dev), weights.behavior_class_weight)
        total = total + weights.lambda_loc * l_loc + weights.lambda_beh * l_beh
        parts.update(loss_loc=float(l_loc.detach()), loss_beh=float(l_beh.detach()))
    parts["loss"] = float(total.detach())
    return total, parts


def train_sft(
    cfg,
    data: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    stage: str = "action",
    init: str | os.PathLike | None = None,
    resume: str | os.PathLike | None = None,
    root: str | os.PathLike | None = None,
    stop_at_step: int | None = None,
    corpus: Sequence[str] | None = None,
    write_final: bool = True,
) -> SFTResult:
    """Run one SFT stage. ``resume``: a training checkpoint dir, or ``"auto"`` for the latest in
    ``out_dir/checkpoints``. ``stop_at_step`` stops early (after checkpointing) as if interrupted.
    ``corpus``: texts for the tiny preset's tokenizer (default: the records' own texts)."""
    from ..configuration import save_config

    if stage not in SFT_STAGES:
        raise ValueError(f"unknown SFT stage {stage!r}; expected one of {list(SFT_STAGES)}")
    pstage = SFT_STAGES[stage]
    sc = cfg.sft
    out_dir = Path(out_dir)
    ckpt_root = out_dir / "checkpoints"
    acc = make_accelerator(sc.bf16)
    main = acc.is_main_process

    records = load_stage_records(data, pstage, root=root)
    if sc.stop_repeat < 1:
        raise ValueError(f"sft.stop_repeat must be >= 1, got {sc.stop_repeat}")
    if sc.phase_repeat < 1:
        raise ValueError(f"sft.phase_repeat must be >= 1, got {sc.phase_repeat}")
    # the stop has its own stop_repeat
    changes = phase_change_records(records, skip=("stop",)) if sc.phase_repeat > 1 and pstage == "action_sft" else []
    if sc.stop_repeat > 1 and pstage == "action_sft":
        stops = [sr for sr in records if sr.record.action is not None and sr.record.action.behavior == "stop"]
        records = records + stops * (sc.stop_repeat - 1)
    records = records + changes * (sc.phase_repeat - 1)
    if resume == "auto":
        resume = latest_checkpoint(ckpt_root)
    if write_final and acc.is_main_process:
        ensure_final_free(out_dir)
    if not resume and not init:
        torch.manual_seed(cfg.seed)
    policy = load_policy(cfg, resume or init, corpus or _corpus(records))
    if sc.encoder_init and not resume and not init:
        from .vision_pretrain import load_pretrained_encoders

        load_pretrained_encoders(policy, sc.encoder_init)
    policy.set_stage(pstage)
    policy.train()
    policy.to(acc.device)
    ds = EncodedDataset(records, policy.processor)
    batches = EpochBatches(len(ds), sc.batch_size, cfg.seed, shuffle=sc.shuffle, rank=acc.process_index, world=acc.num_processes)
    per_epoch = max(1, math.ceil(len(batches) / sc.grad_accum))
    total_steps = sc.max_steps or sc.epochs * per_epoch

    optimizer = build_optimizer(policy.named_parameters(), sc.lr, sc.weight_decay)
    scheduler = build_scheduler(optimizer, total_steps, sc.warmup_ratio, sc.scheduler)
    step, epoch, index = 0, 0, 0
    if resume:
        pos = load_train_state(resume, optimizer, scheduler)
        step, epoch, index = pos["step"], pos["epoch"], pos["index"]
    model, optimizer = acc.prepare(policy, optimizer)
    weights = SFTLossWeights(sc.lambda_omega, sc.lambda_loc, sc.lambda_beh)
    if sc.goal_claim_weight <= 0:
        raise ValueError(f"sft.goal_claim_weight must be > 0, got {sc.goal_claim_weight}")
    if sc.goal_claim_weight != 1.0:
        from ..model.tokenizer import goal_claim_token_ids

        weights.goal_claim_weight = float(sc.goal_claim_weight)
        weights.goal_claim_ids = goal_claim_token_ids(policy.tokenizer)
    if sc.behavior_weighting == "balanced":
        labels = [policy.vocab.index(sr.record.action.behavior) for sr in records if sr.record.action is not None]
        weights.behavior_class_weight = balanced_class_weights(labels, len(policy.vocab))
    elif sc.behavior_weighting != "none":
        raise ValueError(f"sft.behavior_weighting must be none or balanced, got {sc.behavior_weighting!r}")
    with_actions = pstage == "action_sft"

    logger = RunLogger(out_dir, tensorboard=sc.tensorboard, enabled=main, start_step=step)
    if main:
        out_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, out_dir / f"config.sft-{stage}.yaml")
    history: list[dict[str, Any]] = []
    stream = iterate_forever(batches.epoch, epoch, index)
    bar = progress_bar(main and sc.progress, total_steps, step, f"sft-{stage}")
    save_every = sc.save_every or per_epoch
    t_last, tok_since = time.perf_counter(), 0
    acc_parts: dict[str, float] = {}
    try:
        while step < total_steps:
            parts_sum: dict[str, float] = {}
            for micro in range(sc.grad_accum):
                ep, idx, b_idx = next(stream)
                batch = ds.batch(b_idx)
                sync = micro == sc.grad_accum - 1
                ctx = acc.no_sync(model) if (not sync and acc.num_processes > 1) else nullcontext()
                with ctx, acc.autocast():
                    out = model(batch, lambda_omega=sc.lambda_omega, run_decoder=with_actions)
                    loss, parts = sft_step_loss(out, batch, weights, with_actions)
                acc.backward(loss / sc.grad_accum)
                tok_since += int(batch["attention_mask"].sum())
                for k, v in parts.items():
                    parts_sum[k] = parts_sum.get(k, 0.0) + v / sc.grad_accum
            grad_norm = float(acc.clip_grad_norm_(model.parameters(), sc.max_grad_norm)) if sc.max_grad_norm > 0 else float("nan")
            lr = optimizer.param_groups[0]["lr"]
            optimizer.step()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            step += 1
            # position of the next micro-batch
            epoch, index = next_position(batches, ep, idx)
            for k, v in parts_sum.items():
                acc_parts[k] = acc_parts.get(k, 0.0) + v
            acc_parts["_n"] = acc_parts.get("_n", 0.0) + 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{parts_sum['loss']:.3f}")
            if step % sc.log_every == 0 or step == total_steps:
                dt = time.perf_counter() - t_last
                n = acc_parts.pop("_n")
                row = {k: v / n for k, v in acc_parts.items()}
                row.update(lr=lr, grad_norm=grad_norm, epoch=epoch, tokens_per_s=tok_since * acc.num_processes / max(dt, 1e-9), step_time_s=dt / n)
                logger.log(step, row, prefix=f"sft_{stage}")
                history.append({"step": step, **row})
                acc_parts, t_last, tok_since = {}, time.perf_counter(), 0
            stopping = stop_at_step is not None and step >= stop_at_step
            if step % save_every == 0 or stopping or step == total_steps:
                acc.wait_for_everyone()
                if main:
                    save_checkpoint(
                        ckpt_root, step, acc.unwrap_model(model), optimizer.optimizer if hasattr(optimizer, "optimizer") else optimizer,
                        scheduler, {"epoch": epoch, "index": index, "stage": stage},
                        metadata={"trainer": f"sft-{stage}", "step": step}, keep_last=sc.keep_last,
                    )
            if stopping:
                break
    finally:
        if bar is not None:
            bar.close()
        logger.close()
    policy = acc.unwrap_model(model)
    final = None
    if write_final and step >= total_steps and main:
        final = save_final(out_dir, policy, {"trainer": f"sft-{stage}", "step": step})
    return SFTResult(out_dir=out_dir, final=final, steps=step, history=history, policy=policy)


__all__ = ["SFT_STAGES", "SFTResult", "train_sft", "sft_step_loss", "load_policy", "make_accelerator"]
