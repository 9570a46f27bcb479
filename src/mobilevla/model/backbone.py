"""The reasoning backbone: any Hugging Face causal LM, plus ``peft`` LoRA.

* ``model.backbone == "tiny-llama"``: a ``LlamaForCausalLM`` built from the config fields.
* a local directory: a plain HF causal LM (``config.json`` at the top) or the NaVILA layout
  (``llm/``, ``vision_tower/``, ``mm_projector/``). Local files only; nothing is downloaded.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn

from .config import LoRAConfig, ModelConfig

TINY = "tiny-llama"


def navila_layout(path: str) -> dict[str, Path | None] | None:
    """``{"llm", "vision_tower", "mm_projector"}`` paths when ``path`` is a NaVILA directory."""
    if not path or path == TINY:
        return None
    p = Path(path)
    if (p / "llm" / "config.json").exists():
        return {
            "llm": p / "llm",
            "vision_tower": (p / "vision_tower") if (p / "vision_tower" / "config.json").exists() else None,
            "mm_projector": (p / "mm_projector") if (p / "mm_projector").is_dir() else None,
        }
    return None


def llm_dir(cfg: ModelConfig) -> Path:
    lay = navila_layout(cfg.backbone)
    if lay is not None:
        return lay["llm"]  # type: ignore[return-value]
    p = Path(cfg.backbone)
    if not (p / "config.json").exists():
        raise FileNotFoundError(
            f"model.backbone={cfg.backbone!r} is neither 'tiny-llama' nor a local Hugging Face directory "
            "(expected config.json there, or NaVILA's llm/config.json); set MOBILEVLA_NAVILA_PATH or "
            "model.backbone to the downloaded checkpoint"
        )
    return p


def torch_dtype(name: str) -> torch.dtype:
    try:
        return {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[name]
    except KeyError:
        raise ValueError(f"model.torch_dtype must be float32|bfloat16|float16, got {name!r}") from None


def build_tiny_llama(cfg: ModelConfig, tokenizer) -> nn.Module:
    from transformers import LlamaConfig, LlamaForCausalLM

    vocab = max(cfg.vocab_size, len(tokenizer))
    lc = LlamaConfig(
        vocab_size=vocab,
        hidden_size=cfg.hidden_size,
        intermediate_size=cfg.intermediate_size,
        num_hidden_layers=cfg.num_layers,
        num_attention_heads=cfg.num_heads,
        num_key_value_heads=cfg.num_kv_heads or cfg.num_heads,
        max_position_embeddings=cfg.max_seq_len,
        rms_norm_eps=1e-5,
        tie_word_embeddings=False,
        pad_token_id=tokenizer.pad_token_id,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        attn_implementation="sdpa",
    )
    return LlamaForCausalLM(lc).to(torch_dtype(cfg.torch_dtype))


def load_local_lm(cfg: ModelConfig) -> nn.Module:
    from transformers import AutoModelForCausalLM

    d = llm_dir(cfg)
    lm = AutoModelForCausalLM.from_pretrained(str(d), local_files_only=True, dtype=torch_dtype(cfg.torch_dtype), attn_implementation="sdpa")
    h = lm.config.get_text_config().hidden_size
    if h != cfg.hidden_size:
        raise ValueError(f"{d}: the backbone's hidden_size is {h}, but model.hidden_size={cfg.hidden_size}; set model.hidden_size={h}")
    return lm


def build_backbone(cfg: ModelConfig, tokenizer) -> nn.Module:
    """The causal LM (LoRA not applied yet). Its vocabulary covers the tokenizer."""
    lm = build_tiny_llama(cfg, tokenizer) if cfg.backbone == TINY else load_local_lm(cfg)
    n_emb = lm.get_input_embeddings().weight.shape[0]
    if len(tokenizer) > n_emb:
        # only the never-looked-up observation placeholders can be new; rows are harmless
        lm.resize_token_embeddings(len(tokenizer), mean_resizing=False)
    return lm


def apply_lora(lm: nn.Module, lora: LoRAConfig) -> nn.Module:
    """Wrap ``lm`` with ``peft`` LoRA adapters (base weights frozen by peft)."""
    from peft import LoraConfig, get_peft_model

    pc = LoraConfig(r=lora.r, lora_alpha=lora.alpha, lora_dropout=lora.dropout, target_modules=list(lora.target_modules), task_type="CAUSAL_LM")
    return get_peft_model(lm, pc)


def lm_parts(lm: nn.Module) -> tuple[nn.Module, nn.Module, nn.Module]:
    """``(causal_lm, body, lm_head)``: the body returns last-layer (post-norm) hidden states, so
    generation can apply ``lm_head`` to the last position only."""
    base = lm.get_base_model() if hasattr(lm, "get_base_model") else lm
    body = base.get_decoder() if hasattr(base, "get_decoder") else base.model
    return base, body, base.get_output_embeddings()
