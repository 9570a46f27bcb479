"""What an ablation row changes (``Variant``), the whole-system config of an experiment's
training stages (``build_config``), and the No-CoT / modality rewrite of a dataset."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .presets import ExperimentConfig


@dataclass
class Variant:
    """What an ablation changes. ``cfg`` overrides apply to every training stage."""

    name: str = "default"
    cfg: list[str] = field(default_factory=list)  # dotted MobileVLAConfig overrides
    rationale: tuple[str, ...] | None = None  # granularities whose rationale is kept (None: all)
    modalities: tuple[str, ...] | None = None  # observation modalities kept (None: all)
    objective: str | None = "grpo"  # grpo | ppo | reward_sft | None (SFT only)
    interfaces: tuple[str, ...] | None = None  # evaluated action interfaces (None: the experiment's)


def build_config(p: ExperimentConfig, v: Variant, stage_overrides: list[str] = ()):
    """``(MobileVLAConfig, overrides)``: the tiny config preset with the experiment's settings,
    the variant's and the stage's overrides (the overrides key the stage folders)."""
    from ..config import load_config

    ov = [
        f"seed={p.seed}", f"sim.image_size={p.image_size}", f"model.image_size={p.image_size}",
        f"model.max_new_tokens={p.max_new_tokens}",
        f"sft.batch_size={p.batch_size}", f"sft.lr={p.sft_lr}", f"sft.bf16={str(p.bf16).lower()}",
        "sft.tensorboard=false", "sft.log_every=5", "sft.save_every=0", "sft.keep_last=1",
        f"grpo.steps={p.grpo_steps}", f"grpo.num_generations={p.grpo_generations}", f"grpo.inputs_per_update={p.grpo_inputs}",
        f"grpo.lr={p.grpo_lr}", f"grpo.max_new_tokens={p.max_new_tokens}", f"grpo.bf16={str(p.bf16).lower()}",
        "grpo.tensorboard=false", "grpo.save_every=0", "grpo.keep_last=1", "grpo.epochs_per_batch=2",
        *p.model_overrides, *([f"model.perception={p.perception}"] if p.perception != "sensors" else []),
        *([f"sft.phase_repeat={p.phase_repeat}"] if p.phase_repeat != 1 else []),
        *([f"sft.goal_claim_weight={p.goal_claim_weight}"] if p.goal_claim_weight != 1 else []), *v.cfg, *stage_overrides,
    ]
    return load_config("tiny", overrides=ov), ov


def without_display(overrides: list[str]) -> list[str]:
    """The overrides less the progress bars' switches, which change no result: a run with
    ``--quiet`` finds the folders of one without it."""
    return [o for o in overrides if o.split("=", 1)[0] not in ("sft.progress", "grpo.progress")]


def sft_only(overrides: list[str]) -> list[str]:
    """The overrides that matter to the SFT stages (GRPO settings do not: shared SFT folders)."""
    return [o for o in without_display(overrides) if not o.startswith("grpo.")]


NO_COT = "I act on the instruction and the current observation."  # constant rationale: no information


def rewrite_rationale(src: Path, dst: Path, keep: tuple[str, ...] | None, modalities: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Copy a dataset, replacing the rationale of records whose granularity is not in ``keep``
    with the constant ``NO_COT`` (answers and action targets untouched: the paper's No-CoT),
    and dropping observation modalities not in ``modalities``."""
    from ..schema import OBJECTS, format_output, parse_output

    n, replaced = 0, 0
    with open(src, encoding="utf-8") as fi, open(dst, "w", encoding="utf-8") as fo:
        for line in fi:
            if not line.strip():
                continue
            r = json.loads(line)
            n += 1
            if keep is not None and r["granularity"] not in keep:
                _, ans = parse_output(r["output"])
                r["output"] = format_output(NO_COT, ans)
                replaced += 1
            if modalities is not None:
                r["observation"] = {m: v for m, v in r["observation"].items() if m in modalities or m == OBJECTS}
            fo.write(json.dumps(r, separators=(",", ":")) + "\n")
    return {"records": n, "rationale_replaced": replaced}


__all__ = ["Variant", "build_config", "without_display", "sft_only", "NO_COT", "rewrite_rationale"]
