"""Model configuration (owned by ``mobilevla.model``): backbone, encoders, projectors, decoder.

Only dataclasses here (no torch import), so config parsing and ``--help`` stay fast.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from typing import Any

from ..configuration import ConfigError, PresetRegistry, merge_dict
from ..types import DEFAULT_BEHAVIORS


@dataclass
class LoRAConfig:
    enabled: bool = False  # the tiny preset trains its small backbone fully
    r: int = 16
    alpha: int = 32
    dropout: float = 0.05
    target_modules: list[str] = field(
        default_factory=lambda: ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
    )


@dataclass
class DecoderConfig:
    # dual_query (the paper) | mean_pool_mlp | single_query | shared_query_dual_head
    variant: str = "dual_query"
    conditioning: str = "obs+reasoning"  # obs+reasoning | obs | reasoning
    num_heads: int = 8  # the paper: one cross-attention layer, 8 heads, width = backbone hidden size
    num_layers: int = 1
    head_hidden: int = 0  # 0: width of the backbone
    dropout: float = 0.0


@dataclass
class ModelConfig:
    # Backbone: "tiny-llama" builds a LlamaForCausalLM from the fields below; anything else is a
    # local Hugging Face directory (NaVILA layout llm/, vision_tower/, mm_projector/ or a plain LM).
    backbone: str = "tiny-llama"
    tokenizer: str = ""  # "" = the backbone's own (llm/ for NaVILA); tiny: trained on the corpus
    hidden_size: int = 256
    num_layers: int = 4
    num_heads: int = 4
    num_kv_heads: int = 0  # 0: = num_heads (tiny preset only; a local backbone brings its own)
    intermediate_size: int = 688
    vocab_size: int = 2048
    max_seq_len: int = 512
    rgb_encoder: str = "tiny_cnn"  # tiny_cnn | siglip
    depth_encoder: str = "tiny_cnn"  # tiny_cnn | depth_anything_v2
    point_encoder: str = "tiny_point"  # tiny_point | point_transformer | ptv3
    # Local directories of pretrained encoders ("" = NaVILA's vision_tower/ for siglip when the
    # backbone is a NaVILA directory; otherwise required by siglip / depth_anything_v2).
    rgb_encoder_path: str = ""
    depth_encoder_path: str = ""
    point_encoder_path: str = ""
    rgb_projector: str = "mlp"  # mlp | navila_downsample (NaVILA's 2x2 downsample + MLP)
    freeze_encoders: bool = False  # the full preset freezes them, as the paper does
    rgb_frames: int = 2  # RGB history frames (current frame last)
    rgb_frame_stride: int = 1  # steps between those frames (history.frame_steps; 1: consecutive steps)
    rgb_tokens: int = 16  # token budgets per modality (after pooling / projection); rgb is per frame
    depth_tokens: int = 8
    point_tokens: int = 8
    image_size: int = 64
    num_points: int = 512
    point_channels: int = 3  # xyz only by default; 6 = xyz + rgb
    depth_max_m: float = 10.0  # depth normalisation: clip to [0, depth_max_m] then divide
    # json: the state-action history verbatim (the authors' schema); nav: only the executed
    # commands ("move forward 20 cm; turn left 15 degrees"), ~7x fewer tokens, no world poses;
    # nav_step: nav plus the index of the step being decided ("History (step 12): ...")
    history_format: str = "json"
    # nav formats: name the behavior of every entry that is neither locomotion nor stop before
    # its command ("transport: move forward 25 cm", "grasp: stop"), as the authors' json pairs
    # carry it. Without it a G1 walking while it holds an object (transport) and walking to it
    # (locomotion) have the same history; off: the measured R2R presets (only locomotion and stop).
    history_behaviors: bool = False
    # Order of the prompt after the observation tokens. instruction_last: mode, history,
    # instruction, so the instruction's goal ("Stop next to the pink chair.") always sits just
    # before the reasoning, whatever the history's length; history_last: mode, instruction,
    # history (the layout of checkpoints whose config.yaml has no prompt_layout). Measured: a
    # tiny backbone trained with history_last names the instruction's goal at step 0 in 1 of 32
    # training records (no history, so the goal is 3 tokens away instead of ~60) and in 31 of
    # 32 at step 10.
    prompt_layout: str = "instruction_last"
    # What the model perceives: sensors (RGB frames, depth, points) or object_list, a diagnosis
    # variant in which the simulator's list of objects in view and the robot's room replace the
    # RGB frames (schema.objects; needs data.object_list=true; simulator only, never a robot)
    perception: str = "sensors"
    torch_dtype: str = "float32"  # float32 | bfloat16
    # Inference
    action_interface: str = "decoder"  # decoder | parsing (the paper's deterministic baseline)
    max_new_tokens: int = 96
    # A confidence floor on the reasoning's goal claim ("The goal is in view", on which the stop
    # follows): the claim needs p(in) / (p(in) + p(not)) >= this, else the text says "not"
    # (generation.GoalClaimRule). 0: off (plain greedy / sampled decoding). Acting only; training
    # rollouts (GRPO) sample the model's own distribution.
    goal_claim_min_prob: float = 0.0
    # A stop obeyed only when the next decision, one forward step later, says stop again (this
    # many times; history.StopConfirmation). 0: every stop at once. Acting only (the evaluation's
    # checkpoint policy; the server advertises it to the robot runtime).
    stop_confirmations: int = 0
    # A turn on the spot keeps its direction until the policy does something else or has turned
    # a full circle (history.TurnCommitment). Acting only, like stop_confirmations.
    turn_commitment: bool = False
    nav_period_s: float = 1.0  # parsing: 'move forward N cm' -> vx = N/100/nav_period_s m/s
    lora: LoRAConfig = field(default_factory=LoRAConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)


# The tiny backbone: small enough that one token's weights (2.1 MB fp32) stay in a CPU's L3
# cache, so batch-1 generation is not bound by DRAM bandwidth (benchmarks/bench_model.py)
TINY_MODEL = {"hidden_size": 128, "num_layers": 2, "num_heads": 4, "intermediate_size": 344, "rgb_tokens": 8, "vocab_size": 1024}

# The model of each named preset (the whole-system presets in ``mobilevla.config`` use these).
MODEL_PRESETS: PresetRegistry[ModelConfig] = PresetRegistry("model")


@MODEL_PRESETS.register("tiny", "small Llama (hidden 128, 2 layers, vocab 1024) from scratch + small trainable encoders")
def tiny_model_config() -> ModelConfig:
    """The ``tiny`` preset's model: ``ModelConfig`` with ``TINY_MODEL``."""
    return replace(ModelConfig(), **TINY_MODEL)


@MODEL_PRESETS.register("small", "the tiny recipe at hidden 256, 4 layers, vocab 2048 (ModelConfig's defaults)")
def small_model_config() -> ModelConfig:
    return ModelConfig()


@MODEL_PRESETS.register("navila-8b", "local NaVILA / LLaMA-3-8B, SigLIP, Depth Anything V2, point transformer, LoRA r16, bf16")
def navila_8b_model_config() -> ModelConfig:
    """The paper's model: a local NaVILA checkpoint (``MOBILEVLA_NAVILA_PATH``) with frozen
    pretrained encoders and LoRA r16 / alpha 32 on the backbone."""
    return ModelConfig(
        backbone=os.environ.get("MOBILEVLA_NAVILA_PATH", "checkpoints/navila-llama3-8b-8f"),
        hidden_size=4096,
        num_layers=32,
        num_heads=32,
        num_kv_heads=8,
        intermediate_size=14336,
        vocab_size=128256,
        max_seq_len=4096,
        rgb_encoder="siglip",
        depth_encoder="depth_anything_v2",
        point_encoder="point_transformer",
        rgb_projector="navila_downsample",
        freeze_encoders=True,
        rgb_frames=8,
        rgb_tokens=196,
        depth_tokens=64,
        point_tokens=64,
        image_size=384,
        num_points=4096,
        torch_dtype="bfloat16",
        lora=LoRAConfig(enabled=True, r=16, alpha=32),
        decoder=DecoderConfig(num_heads=8),
    )


@dataclass
class PolicyConfig:
    """What a ``MobileVLAPolicy`` is built from: the model, its behavior vocabulary, the seed of
    its initial weights and the preset's name. The whole-system ``MobileVLAConfig`` has these
    same fields (and more), so either builds a policy; a checkpoint's config.yaml holds these
    sections (and, for a policy built from the whole-system config, the other sections too, which
    a reload leaves out)."""

    preset: str = "tiny"
    seed: int = 0
    behaviors: list[str] = field(default_factory=lambda: list(DEFAULT_BEHAVIORS))
    model: ModelConfig = field(default_factory=tiny_model_config)


POLICY_SECTIONS = ("preset", "seed", "behaviors", "model")


def policy_config(preset: str = "tiny") -> PolicyConfig:
    """The ``PolicyConfig`` of a named preset (ConfigError naming the closest one if unknown)."""
    return PolicyConfig(preset=preset, model=MODEL_PRESETS.get(preset))


def policy_config_from_dict(data: dict[str, Any]) -> PolicyConfig:
    """The ``PolicyConfig`` in a saved config (a checkpoint's config.yaml): its preset's model,
    overlaid strictly with the saved ``preset``, ``seed``, ``behaviors`` and ``model`` sections;
    any other section (the rest of a whole-system config) is not part of the policy."""
    preset = data.get("preset", "tiny")
    if not isinstance(preset, str):
        raise ConfigError(f"preset must be a name, got {preset!r}")
    return merge_dict(policy_config(preset), {k: data[k] for k in POLICY_SECTIONS if k in data})
