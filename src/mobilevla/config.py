"""The whole-system configuration and its named presets.

``MobileVLAConfig`` composes each part's own dataclass. Presets:

* ``tiny`` (default): a small Llama backbone (hidden 128, 2 layers, vocab 1024:
  ``model.config.TINY_MODEL``) trained from scratch with its own BPE tokenizer and small
  trainable encoders; the model ``mobilevla demo`` trains, evaluates and benchmarks on a
  2-core CPU.
* ``small``: the same recipe at twice the width and depth (hidden 256, 4 layers, vocab 2048:
  ``ModelConfig``'s defaults), about 4x the parameters.
* ``navila-8b``: a local NaVILA / LLaMA-3-8B checkpoint with SigLIP, Depth Anything V2 and a
  point transformer, frozen encoders, LoRA r16/alpha32, bf16 — the paper's configuration.

Load a config with ``load_config(preset="tiny", path="my.yaml", overrides=["sft.lr=1e-4"])``:
preset first, then the YAML file, then the overrides; every step strict.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Sequence

from .configuration import (
    ConfigError,
    PresetRegistry,
    apply_overrides,
    load_yaml_dict,
    merge_dict,
    save_config,
    to_dict,
)
from .data.config import DataConfig
from .deploy.config import RuntimeConfig, ServerConfig
from .eval.config import EvalConfig
from .model.config import ModelConfig, navila_8b_model_config, small_model_config, tiny_model_config
from .sim.config import SimConfig
from .train.config import GRPOConfig, SFTConfig
from .types import DEFAULT_BEHAVIORS

CONFIG_FILENAME = "config.yaml"


@dataclass
class MobileVLAConfig:
    preset: str = "tiny"
    seed: int = 0
    behaviors: list[str] = field(default_factory=lambda: list(DEFAULT_BEHAVIORS))
    sim: SimConfig = field(default_factory=SimConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    sft: SFTConfig = field(default_factory=SFTConfig)
    grpo: GRPOConfig = field(default_factory=GRPOConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    server: ServerConfig = field(default_factory=ServerConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)


PRESETS: PresetRegistry[MobileVLAConfig] = PresetRegistry("config")


@PRESETS.register("tiny", "small Llama (hidden 128, 2 layers) from scratch + small trainable encoders; 2-core CPU in minutes")
def _tiny() -> MobileVLAConfig:
    return MobileVLAConfig(preset="tiny", model=tiny_model_config())


@PRESETS.register("small", "the tiny recipe at hidden 256, 4 layers, vocab 2048 (about 4x the parameters)")
def _small() -> MobileVLAConfig:
    return MobileVLAConfig(preset="small", model=small_model_config())


@PRESETS.register("navila-8b", "local NaVILA / LLaMA-3-8B, SigLIP, Depth Anything V2, PTv3, LoRA r16, bf16 (GPU)")
def _navila_8b() -> MobileVLAConfig:
    return MobileVLAConfig(
        preset="navila-8b",
        sim=SimConfig(image_size=384),
        model=navila_8b_model_config(),
        sft=SFTConfig(batch_size=4, grad_accum=4, bf16=True),
        grpo=GRPOConfig(bf16=True, max_new_tokens=160),
    )


def load_config(
    preset: str = "tiny",
    path: str | os.PathLike | None = None,
    overrides: Sequence[str] = (),
) -> MobileVLAConfig:
    """Preset, then a YAML file (partial, strict), then dotted overrides (strict)."""
    cfg = PRESETS.get(preset)
    if path is not None:
        data = load_yaml_dict(path)
        if "preset" in data and data["preset"] != preset:
            cfg = PRESETS.get(str(data["preset"]))
        try:
            cfg = merge_dict(cfg, data)
        except ConfigError as e:
            raise ConfigError(f"{path}: {e}") from None
    if overrides:
        cfg = apply_overrides(cfg, overrides)
    return cfg


__all__ = [
    "MobileVLAConfig",
    "PRESETS",
    "load_config",
    "save_config",
    "to_dict",
    "ConfigError",
    "CONFIG_FILENAME",
]
