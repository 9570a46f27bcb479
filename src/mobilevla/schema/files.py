"""Whole files: ``validate_file`` (every line's problems, streaming, as ``FILE:LINE: field:
message``) and the checks of the observation files a record references (``--check-files``)."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..io import iter_jsonl_lines
from ..types import DEFAULT_BEHAVIORS, BehaviorVocab
from .validate import MODALITIES, STAGES, Problem, load_json_line, record_warnings, validate_record


@dataclass
class FileCheckSpec:
    """Expected shapes of referenced observation files (``--check-files``)."""

    feature_ndims: tuple[int, ...] = (2, 3)  # [tokens, C] or [frames, tokens, C]
    image_exts: tuple[str, ...] = (".png", ".jpg", ".jpeg")


def resolve_path(path: str, jsonl_dir: Path, root: Path | None) -> Path:
    """Relative paths resolve against ``--root`` when given, else the JSONL file's folder."""
    p = Path(path)
    if p.is_absolute():
        return p
    return (root if root is not None else jsonl_dir) / p


def _check_array(arr: np.ndarray, where: str, ndims: tuple[int, ...], min_last: int | None = None) -> list[str]:
    errs = []
    if arr.ndim not in ndims:
        errs.append(f"{where}: expected {' or '.join(f'{n}-D' for n in ndims)}, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        errs.append(f"{where}: expected a numeric dtype, got {arr.dtype}")
    elif np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
        errs.append(f"{where}: contains NaN or infinite values")
    if min_last is not None and arr.ndim >= 1 and arr.shape[-1] < min_last:
        errs.append(f"{where}: last dimension must be >= {min_last}, got shape {arr.shape}")
    if arr.size == 0:
        errs.append(f"{where}: is empty")
    return errs


def check_observation_files(obs: dict[str, Any], jsonl_dir: Path, root: Path | None) -> list[tuple[str, str]]:
    """Load every referenced file and check shape, dtype and finiteness (no pickle)."""
    out: list[tuple[str, str]] = []
    for mod, spec in obs.items():
        if mod not in MODALITIES or not isinstance(spec, dict):
            continue
        if isinstance(spec.get("features"), str):
            f = f"observation.{mod}.features"
            p = resolve_path(spec["features"], jsonl_dir, root)
            try:
                arr = np.load(p, allow_pickle=False)
            except FileNotFoundError:
                out.append((f, f"file not found: {p}"))
                continue
            except Exception as e:  # unreadable or pickled .npy
                out.append((f, f"cannot load {p}: {e}"))
                continue
            out.extend((f, m) for m in _check_array(arr, str(p), (2, 3)))
        elif isinstance(spec.get("paths"), list):
            for i, rel in enumerate(spec["paths"]):
                if not isinstance(rel, str):
                    continue
                f = f"observation.{mod}.paths[{i}]"
                p = resolve_path(rel, jsonl_dir, root)
                if not p.exists():
                    out.append((f, f"file not found: {p}"))
                    continue
                try:
                    if p.suffix.lower() == ".npy":
                        arr = np.load(p, allow_pickle=False)
                    else:
                        from PIL import Image

                        with Image.open(p) as im:
                            arr = np.asarray(im)
                except Exception as e:
                    out.append((f, f"cannot load {p}: {e}"))
                    continue
                if mod == "rgb":
                    if arr.ndim != 3 or arr.shape[-1] not in (3, 4):
                        out.append((f, f"{p}: RGB must be [H,W,3], got shape {arr.shape}"))
                elif mod == "depth":
                    out.extend((f, m) for m in _check_array(arr, str(p), (2,)))
                else:
                    out.extend((f, m) for m in _check_array(arr, str(p), (2,), min_last=3))
    return out


def _line_problems(obj: Any, literals: list[str], vocab: BehaviorVocab, stage: str | None) -> Iterator[tuple[str, str, bool]]:
    """``(field, message, warning)`` for one parsed line."""
    for name in dict.fromkeys(literals):
        yield "json", f"non-standard JSON number {name} (the authors' reader accepts it; strict JSON does not)", True
    for fld, msg in validate_record(obj, vocab=vocab, stage=stage):
        yield fld, msg, False
    for fld, msg in record_warnings(obj, vocab=vocab, stage=stage):
        yield fld, msg, True


def validate_file(
    path: str | os.PathLike,
    *,
    stage: str | None = None,
    root: str | os.PathLike | None = None,
    check_files: bool = False,
    vocab: BehaviorVocab | None = None,
    strict: bool = False,
) -> Iterator[Problem]:
    """Stream every problem in a JSONL file. Memory: one line plus 16 bytes per id seen.

    Warnings (``Problem.warning``) are our checks beyond the authors' reader; ``strict``
    reports them as errors."""
    vocab = vocab or BehaviorVocab(DEFAULT_BEHAVIORS)
    if stage is not None and stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; expected one of {list(STAGES)}")
    path = Path(path)
    jsonl_dir = path.parent
    root_p = Path(root) if root is not None else None
    seen: dict[bytes, int] = {}
    shown = str(path)
    try:
        lines = iter_jsonl_lines(path)
        for n, raw in lines:
            try:
                obj, literals = load_json_line(raw)
            except json.JSONDecodeError as e:
                yield Problem(shown, n, "json", f"invalid JSON: {e.msg} at column {e.colno}")
                continue
            except (ValueError, RecursionError) as e:
                yield Problem(shown, n, "json", f"invalid JSON: {e}")
                continue
            for fld, msg, warning in _line_problems(obj, literals, vocab, stage):
                yield Problem(shown, n, fld, msg, warning and not strict)
            if isinstance(obj, dict) and isinstance(obj.get("id"), str):
                key = hashlib.blake2b(obj["id"].encode("utf-8"), digest_size=16).digest()
                if key in seen:
                    yield Problem(shown, n, "id", f"duplicate id {obj['id']!r} (first on line {seen[key]})", not strict)
                else:
                    seen[key] = n
            if check_files and isinstance(obj, dict) and isinstance(obj.get("observation"), dict):
                for fld, msg in check_observation_files(obj["observation"], jsonl_dir, root_p):
                    yield Problem(shown, n, fld, msg)
    except UnicodeDecodeError as e:
        yield Problem(shown, 0, "file", f"not UTF-8 text: {e}")
    except FileNotFoundError:
        yield Problem(shown, 0, "file", "file not found")


__all__ = ["FileCheckSpec", "resolve_path", "check_observation_files", "validate_file"]
