"""Shared training-loop machinery: optimizer and schedule, logging, data order, checkpoints.

Checkpoints hold no pickle. A training checkpoint is a directory written atomically
(temporary name, then rename; an existing one is never overwritten)::

    step-000120/
      model/                     MobileVLAPolicy.save_pretrained (weights, tokenizer, config, ...)
      train_state.safetensors    optimizer tensors, torch/numpy RNG states, extra module weights
      train_state.json           optimizer param groups + index, scheduler, python RNG, data position

Torch optimizer state is flattened: each tensor ``state[i][name]`` is stored as
``optim.state.<i>.<name>``; the param groups and non-tensor values go to JSON.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np
import torch

from ..io import atomic_write_text, iter_jsonl_lines, parse_json_line, read_jsonl_values

TRAIN_STATE_TENSORS = "train_state.safetensors"
TRAIN_STATE_JSON = "train_state.json"
MODEL_DIR = "model"
STATE_FORMAT = 1


# --------------------------------------------------------------------------------------
# Optimizer and schedule
# --------------------------------------------------------------------------------------


def build_optimizer(
    named_params: Iterable[tuple[str, torch.nn.Parameter]], lr: float, weight_decay: float, betas=(0.9, 0.999)
) -> torch.optim.AdamW:
    """AdamW over the trainable parameters; no weight decay on biases, norms and embeddings' 1-D params."""
    decay, no_decay = [], []
    for name, p in named_params:
        if not p.requires_grad:
            continue
        (no_decay if p.ndim < 2 else decay).append(p)
    if not decay and not no_decay:
        raise ValueError("no trainable parameters: check the training stage (policy.set_stage)")
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=lr, betas=betas)


def lr_lambda(step: int, total_steps: int, warmup_steps: int, kind: str = "cosine") -> float:
    """Multiplier of the base lr after ``step`` optimizer steps: linear warmup, then cosine/linear/constant."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    if kind == "constant":
        return 1.0
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    if kind == "cosine":
        return 0.5 * (1.0 + math.cos(math.pi * progress))
    if kind == "linear":
        return 1.0 - progress
    raise ValueError(f"unknown scheduler {kind!r}; expected cosine, linear or constant")


class _Lambda:
    """A picklable-free, JSON-describable lr lambda (LambdaLR stores its __dict__ in state_dict)."""

    def __init__(self, total_steps: int, warmup_steps: int, kind: str):
        self.total_steps, self.warmup_steps, self.kind = total_steps, warmup_steps, kind

    def __call__(self, step: int) -> float:
        return lr_lambda(step, self.total_steps, self.warmup_steps, self.kind)


def build_scheduler(optimizer: torch.optim.Optimizer, total_steps: int, warmup_ratio: float, kind: str = "cosine"):
    """LambdaLR with ``ceil(warmup_ratio * total_steps)`` warmup steps (3% in the paper)."""
    warmup = int(math.ceil(warmup_ratio * total_steps)) if warmup_ratio > 0 else 0
    lr_lambda(0, total_steps, warmup, kind)  # validates ``kind``
    return torch.optim.lr_scheduler.LambdaLR(optimizer, _Lambda(total_steps, warmup, kind))


# --------------------------------------------------------------------------------------
# Deterministic data order
# --------------------------------------------------------------------------------------


class EpochBatches:
    """Shuffled batches of dataset indices, a pure function of (seed, epoch): resumable anywhere.

    With several processes each takes every ``world``-th batch (rank r: batches r, r+world, ...).
    """

    def __init__(self, n: int, batch_size: int, seed: int, shuffle: bool = True, drop_last: bool = False, rank: int = 0, world: int = 1):
        if n <= 0:
            raise ValueError("the dataset is empty")
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        self.n, self.batch_size, self.seed, self.shuffle, self.drop_last = n, batch_size, seed, shuffle, drop_last
        self.rank, self.world = rank, world

    def epoch(self, epoch: int) -> list[list[int]]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = list(range(self.n))
        batches = [order[i : i + self.batch_size] for i in range(0, self.n, self.batch_size)]
        if self.drop_last and len(batches) > 1 and len(batches[-1]) < self.batch_size:
            batches.pop()
        per_rank = len(batches) // self.world if self.world > 1 else len(batches)
        return batches[self.rank :: self.world][:per_rank]

    def __len__(self) -> int:
        return len(self.epoch(0))


# --------------------------------------------------------------------------------------
# Logging
# --------------------------------------------------------------------------------------


class RunLogger:
    """One JSON object per logged step in ``log.jsonl`` and the same scalars in TensorBoard
    under ``tb/``. A run that starts at ``start_step`` (a resumed run: the checkpoint's step;
    a fresh one: 0) first drops the rows after it, so the steps it redoes are not logged twice."""

    def __init__(self, out_dir: str | os.PathLike, tensorboard: bool = True, enabled: bool = True,
                 start_step: int | None = None):
        self.out_dir = Path(out_dir)
        self.enabled = enabled
        self.path = self.out_dir / "log.jsonl"
        self._tb = None
        if enabled:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            if start_step is not None:
                truncate_log(self.path, start_step)
            if tensorboard:
                from torch.utils.tensorboard import SummaryWriter

                purge = {"purge_step": start_step + 1} if start_step else {}
                self._tb = SummaryWriter(str(self.out_dir / "tb"), **purge)

    def log(self, step: int, values: dict[str, Any], prefix: str = "train") -> None:
        if not self.enabled:
            return
        row = {"step": int(step), "time": round(time.time(), 3), **values}
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(row, allow_nan=True) + "\n")
        if self._tb is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                    self._tb.add_scalar(f"{prefix}/{k}", v, step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.flush()
            self._tb.close()
            self._tb = None


def truncate_log(path: str | os.PathLike, last_step: int) -> int:
    """Keep the rows of ``log.jsonl`` up to ``last_step`` (atomically); returns how many were dropped."""
    path = Path(path)
    if not path.exists():
        return 0
    kept, dropped = [], 0
    for n, line in iter_jsonl_lines(path):
        try:
            step = int(parse_json_line(f"{path}:{n}", line).get("step", 0))
        except (ValueError, TypeError, AttributeError):
            dropped += 1  # a torn last line of a crashed run
            continue
        if step <= last_step:
            kept.append(line if line.endswith("\n") else line + "\n")
        else:
            dropped += 1
    if dropped:
        atomic_write_text(path, "".join(kept))
    return dropped


def read_log(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The rows of a run's ``log.jsonl``; a line that is not JSON raises naming ``FILE:LINE``."""
    return read_jsonl_values(path)


# --------------------------------------------------------------------------------------
# Flattened optimizer state and RNG
# --------------------------------------------------------------------------------------


def _json_safe(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    raise TypeError(f"cannot store {type(v).__name__} in a checkpoint's JSON")


def flatten_optimizer_state(sd: dict[str, Any], prefix: str = "optim") -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """torch optimizer ``state_dict`` -> (tensors, JSON meta)."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, st in sd["state"].items():
        for name, val in st.items():
            if torch.is_tensor(val):
                tensors[f"{prefix}.state.{idx}.{name}"] = val.detach().cpu().clone()
            else:
                scalars.setdefault(str(idx), {})[name] = _json_safe(val)
    meta = {"param_groups": _json_safe(sd["param_groups"]), "scalars": scalars, "ids": [str(i) for i in sd["state"]]}
    return tensors, meta


def unflatten_optimizer_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any], prefix: str = "optim") -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {int(i): {} for i in meta["ids"]}
    head = f"{prefix}.state."
    for key, val in tensors.items():
        if key.startswith(head):
            idx, name = key[len(head) :].split(".", 1)
            state[int(idx)][name] = val
    for idx, d in meta["scalars"].items():
        state[int(idx)].update(d)
    return {"state": state, "param_groups": meta["param_groups"]}


def capture_rng(generators: dict[str, torch.Generator] | None = None) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Python, numpy, torch (CPU + CUDA) and named generators' states as (tensors, JSON)."""
    tensors = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    for name, g in (generators or {}).items():
        tensors[f"rng.gen.{name}"] = g.get_state()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    tensors["rng.numpy.keys"] = torch.from_numpy(np.asarray(keys, dtype=np.uint32).astype(np.int64))
    py_version, py_state, py_gauss = random.getstate()
    meta = {
        "python": [py_version, list(py_state), py_gauss],
        "numpy": {"kind": kind, "pos": int(pos), "has_gauss": int(has_gauss), "cached": float(cached)},
    }
    return tensors, meta


def restore_rng(tensors: dict[str, torch.Tensor], meta: dict[str, Any], generators: dict[str, torch.Generator] | None = None) -> None:
    torch.set_rng_state(tensors["rng.torch"])
    if torch.cuda.is_available():
        states = [tensors[k] for k in sorted(k for k in tensors if k.startswith("rng.cuda."))]
        if states:
            torch.cuda.set_rng_state_all(states)
    for name, g in (generators or {}).items():
        key = f"rng.gen.{name}"
        if key not in tensors:
            raise KeyError(f"checkpoint has no state for generator {name!r}")
        g.set_state(tensors[key])
    n = meta["numpy"]
    np.random.set_state((n["kind"], tensors["rng.numpy.keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    v, s, gauss = meta["python"]
    random.setstate((v, tuple(s), gauss))


# --------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------


def step_dir_name(step: int) -> str:
    return f"step-{step:06d}"


def save_checkpoint(
    ckpt_root: str | os.PathLike,
    step: int,
    policy: Any,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    position: dict[str, Any],
    *,
    generators: dict[str, torch.Generator] | None = None,
    modules: dict[str, torch.nn.Module] | None = None,
    metadata: dict[str, Any] | None = None,
    keep_last: int = 0,
) -> Path:
    """Write ``ckpt_root/step-NNNNNN`` atomically; refuses to overwrite. ``keep_last`` > 0 prunes older ones."""
    from safetensors.torch import save_file

    root = Path(ckpt_root)
    root.mkdir(parents=True, exist_ok=True)
    final = root / step_dir_name(step)
    if final.exists():
        raise FileExistsError(f"checkpoint {final} exists; refusing to overwrite it")
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=root))
    try:
        policy.save_pretrained(tmp / MODEL_DIR, metadata=metadata)
        tensors, optim_meta = flatten_optimizer_state(optimizer.state_dict())
        rng_tensors, rng_meta = capture_rng(generators)
        tensors.update(rng_tensors)
        for mname, mod in (modules or {}).items():
            for k, v in mod.state_dict().items():
                tensors[f"module.{mname}.{k}"] = v.detach().cpu().contiguous()
        save_file(tensors, str(tmp / TRAIN_STATE_TENSORS))
        meta = {
            "format": STATE_FORMAT,
            "step": int(step),
            "position": _json_safe(position),
            "optimizer": optim_meta,
            "scheduler": _json_safe(scheduler.state_dict()) if scheduler is not None else None,
            "rng": rng_meta,
            "modules": sorted(modules or {}),
        }
        (tmp / TRAIN_STATE_JSON).write_text(json.dumps(meta), encoding="utf-8")
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if keep_last > 0:
        for old in list_checkpoints(root)[:-keep_last]:
            shutil.rmtree(old, ignore_errors=True)
    return final


def list_checkpoints(ckpt_root: str | os.PathLike) -> list[Path]:
    root = Path(ckpt_root)
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("step-") and (p / TRAIN_STATE_JSON).exists())


def latest_checkpoint(ckpt_root: str | os.PathLike) -> Path | None:
    c = list_checkpoints(ckpt_root)
    return c[-1] if c else None


def model_dir(path: str | os.PathLike) -> Path:
    """The policy directory inside a training checkpoint, or ``path`` itself for a plain policy checkpoint."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    return p / MODEL_DIR if (p / MODEL_DIR).is_dir() else p


def load_train_state(
    ckpt: str | os.PathLike,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    *,
    generators: dict[str, torch.Generator] | None = None,
    modules: dict[str, torch.nn.Module] | None = None,
) -> dict[str, Any]:
    """Restore optimizer, scheduler, RNG and extra modules; returns the saved data position (with ``step``)."""
    from safetensors.torch import load_file

    ckpt = Path(ckpt)
    jpath = ckpt / TRAIN_STATE_JSON
    if not jpath.exists():
        raise FileNotFoundError(f"{ckpt} is not a training checkpoint (no {TRAIN_STATE_JSON}); use --init for weights only")
    meta = json.loads(jpath.read_text(encoding="utf-8"))
    if meta.get("format") != STATE_FORMAT:
        raise ValueError(f"{jpath}: unsupported train-state format {meta.get('format')!r}")
    tensors = load_file(str(ckpt / TRAIN_STATE_TENSORS))
    sd = unflatten_optimizer_state(tensors, meta["optimizer"])
    if len(sd["param_groups"]) != len(optimizer.param_groups) or any(
        len(a["params"]) != len(b["params"]) for a, b in zip(sd["param_groups"], optimizer.param_groups)
    ):
        raise ValueError(f"{ckpt}: optimizer state does not match the trainable parameters (different stage or model?)")
    optimizer.load_state_dict(sd)
    if scheduler is not None and meta["scheduler"] is not None:
        scheduler.load_state_dict(meta["scheduler"])
    for mname, mod in (modules or {}).items():
        head = f"module.{mname}."
        mod.load_state_dict({k[len(head) :]: v for k, v in tensors.items() if k.startswith(head)})
    restore_rng(tensors, meta["rng"], generators)
    return {"step": meta["step"], **meta["position"]}


def iterate_forever(batches_fn, start_epoch: int, start_index: int) -> Iterator[tuple[int, int, list[int]]]:
    """Yield (epoch, index_in_epoch, batch) from a resumable position onwards, cycling epochs."""
    epoch, idx = start_epoch, start_index
    while True:
        batches = batches_fn(epoch)
        while idx < len(batches):
            yield epoch, idx, batches[idx]
            idx += 1
        epoch, idx = epoch + 1, 0


# --------------------------------------------------------------------------------------
# The tail every training loop shares
# --------------------------------------------------------------------------------------


def progress_bar(enabled: bool, total: int, initial: int, desc: str):
    """A tqdm bar over optimizer steps, or None when not ``enabled``."""
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="step", dynamic_ncols=True)


def next_position(batches: "EpochBatches", epoch: int, index: int) -> tuple[int, int]:
    """(epoch, index) of the batch after ``index`` of ``epoch`` (the data position a checkpoint keeps)."""
    return (epoch, index + 1) if index + 1 < len(batches.epoch(epoch)) else (epoch + 1, 0)


def ensure_final_free(out_dir: Path) -> None:
    """Refuse before any training when ``out_dir/final`` exists: the run would end by writing it,
    and ``save_final`` never overwrites. Continuing a finished run to more steps keeps its old
    ``final`` only if it is moved aside first."""
    final = Path(out_dir) / "final"
    if final.exists():
        raise FileExistsError(
            f"{final} exists (a finished run); this run would end by writing it, and a final policy is never "
            f"overwritten: move it aside (e.g. to {final.name}-old) to train on, or choose a new --out"
        )


def save_final(out_dir: Path, policy, metadata: dict[str, Any]) -> Path:
    """``policy.save_pretrained(out_dir / "final")``; an existing ``final`` is never overwritten."""
    ensure_final_free(out_dir)
    final = out_dir / "final"
    policy.save_pretrained(final, metadata=metadata)
    return final


__all__ = [
    "ensure_final_free",
    "progress_bar",
    "next_position",
    "save_final",
    "build_optimizer",
    "build_scheduler",
    "lr_lambda",
    "EpochBatches",
    "RunLogger",
    "truncate_log",
    "read_log",
    "flatten_optimizer_state",
    "unflatten_optimizer_state",
    "capture_rng",
    "restore_rng",
    "save_checkpoint",
    "load_train_state",
    "list_checkpoints",
    "latest_checkpoint",
    "model_dir",
    "step_dir_name",
    "iterate_forever",
]
