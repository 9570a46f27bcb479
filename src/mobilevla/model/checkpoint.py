"""Policy checkpoints: a directory written atomically, never overwriting, no pickle.

Layout (format version 1)::

    CKPT/
      model.safetensors      every tensor that is not an external frozen pretrained weight
      tokenizer.json (+ tokenizer_config.json ...)   the tokenizer, HF format
      config.yaml            the config the policy was built from: its PolicyConfig sections
                             (preset, seed, behaviors, model), which a reload rebuilds it from,
                             and, for a policy built from the whole-system MobileVLAConfig (a
                             training run), the other sections too, as the run's record
      behaviors.json         the behavior vocabulary, in class-id order
      metadata.json          format, format_version, mobilevla version, created, param counts,
                             external weights (backbone / encoder directories), dtype, user metadata

With LoRA on a local backbone, or frozen pretrained encoders, those base weights are *not*
copied: ``metadata.json["external"]`` names the directories they are read from again.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Callable

import torch

FORMAT = "mobilevla-policy"
FORMAT_VERSION = 1
WEIGHTS = "model.safetensors"
CONFIG = "config.yaml"
REQUIRED = ("metadata.json", CONFIG, "behaviors.json", WEIGHTS, "tokenizer.json")


class CheckpointError(ValueError):
    """A checkpoint that cannot be read, or does not match the model it is loaded into."""


def write_checkpoint(path: str | os.PathLike, tensors: dict[str, torch.Tensor], write_extra: Callable[[Path], None], metadata: dict[str, Any]) -> Path:
    """Write into a temporary sibling directory, then rename it to ``path``.

    ``write_extra(tmp_dir)`` writes the non-tensor files (tokenizer, config, vocabulary).
    Refuses an existing ``path`` (FileExistsError); leaves nothing behind on failure.
    """
    from safetensors.torch import save_file

    path = Path(path)
    if path.exists():
        raise FileExistsError(f"checkpoint directory {path} already exists; refusing to overwrite it (choose a new name)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        seen: set[int] = set()
        flat = {}
        for k, v in tensors.items():
            v = v.detach().cpu().contiguous()
            if v.data_ptr() in seen:  # shared storage (tied weights): store a copy
                v = v.clone()
            seen.add(v.data_ptr())
            flat[k] = v
        save_file(flat, str(tmp / WEIGHTS), metadata={"format": FORMAT, "format_version": str(FORMAT_VERSION)})
        write_extra(tmp)
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "mobilevla_version": _version(),
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "num_tensors": len(flat),
            **metadata,
        }
        (tmp / "metadata.json").write_text(json.dumps(meta, indent=2, sort_keys=False), encoding="utf-8")
        for f in tmp.iterdir():
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
        if path.exists():
            raise FileExistsError(f"checkpoint directory {path} appeared while writing; refusing to overwrite it")
        os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """Check the directory, its files and its format version; return the metadata."""
    p = Path(path)
    if not p.is_dir():
        raise CheckpointError(f"{p}: not a checkpoint directory (does not exist)" if not p.exists() else f"{p}: not a directory")
    missing = [f for f in REQUIRED if not (p / f).exists()]
    if missing:
        raise CheckpointError(f"{p}: incomplete checkpoint, missing {missing}")
    try:
        meta = json.loads((p / "metadata.json").read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{p}/metadata.json: not valid JSON: {e}") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{p}/metadata.json: format is {meta.get('format')!r}, expected {FORMAT!r}")
    v = meta.get("format_version")
    if not isinstance(v, int):
        raise CheckpointError(f"{p}/metadata.json: format_version missing or not an integer ({v!r})")
    if v > FORMAT_VERSION:
        raise CheckpointError(f"{p}: format_version {v} was written by a newer mobilevla ({meta.get('mobilevla_version')}); this one reads <= {FORMAT_VERSION}")
    if v < 1:
        raise CheckpointError(f"{p}: unsupported format_version {v}")
    return meta


def saved_config(path: str | os.PathLike) -> dict[str, Any]:
    """A checkpoint's config.yaml as saved: the policy's sections and, for a training run, the
    rest of its whole-system config (``CheckpointError`` naming the file if unreadable)."""
    from ..configuration import ConfigError, load_yaml_dict

    try:
        return load_yaml_dict(Path(path) / CONFIG)
    except ConfigError as e:
        raise CheckpointError(f"{Path(path) / CONFIG}: {e}") from None


def read_policy_config(path: str | os.PathLike):
    """The ``PolicyConfig`` in a checkpoint's config.yaml: the saved preset's model
    overlaid with the saved model section (a config.yaml of the whole-system config, as older
    checkpoints and training runs write, gives the same); an unknown preset or key is a
    ``CheckpointError`` naming the file."""
    from ..configuration import ConfigError
    from .config import policy_config_from_dict

    saved = saved_config(path)
    try:
        cfg = policy_config_from_dict(saved)
    except ConfigError as e:
        raise CheckpointError(f"{Path(path) / CONFIG}: {e}") from None
    if "prompt_layout" not in (saved.get("model") or {}):
        # saved before model.prompt_layout existed: it was trained with the older order
        cfg.model.prompt_layout = "history_last"
    return cfg


def read_behaviors(path: str | os.PathLike) -> list[str]:
    p = Path(path) / "behaviors.json"
    try:
        names = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{p}: not valid JSON: {e}") from None
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise CheckpointError(f"{p}: must be a JSON list of behavior names")
    return names


def load_tensors(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    f = Path(path) / WEIGHTS
    try:
        return load_file(str(f))
    except Exception as e:  # corrupt / truncated file
        raise CheckpointError(f"{f}: cannot read safetensors: {e}") from None


def compare_tensors(expected: dict[str, torch.Size], loaded: dict[str, torch.Tensor], where: str) -> list[str]:
    """Exact messages for missing, unexpected and wrongly shaped tensors."""
    probs = []
    miss = sorted(set(expected) - set(loaded))
    extra = sorted(set(loaded) - set(expected))
    if miss:
        probs.append(f"{where}: {len(miss)} tensors missing: {miss[:8]}{' ...' if len(miss) > 8 else ''}")
    if extra:
        probs.append(f"{where}: {len(extra)} unexpected tensors: {extra[:8]}{' ...' if len(extra) > 8 else ''}")
    for k in sorted(set(expected) & set(loaded)):
        if tuple(expected[k]) != tuple(loaded[k].shape):
            probs.append(f"{where}: {k} has shape {tuple(loaded[k].shape)}, the model built from config.yaml expects {tuple(expected[k])}")
    return probs


def _version() -> str:
    from .. import __version__

    return __version__
