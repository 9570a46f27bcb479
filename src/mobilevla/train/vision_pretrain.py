"""Vision pretraining of the tiny encoders on the simulator's object labels (ours, not the paper's).

The paper's encoders are pretrained (SigLIP, Depth Anything V2, PTv3) and frozen. The tiny
preset's encoders start from random weights, and trained only through the language loss they
learn almost nothing: a quick-preset policy wrote the same goal claims ("I see the goal, the
green stool, 1.1 m ahead") with the observations of other samples swapped in (docs/results.md).
This stage gives them what a pretrained encoder brings: before SFT, the RGB and depth
``tiny_cnn`` encoders learn to tell, for each column of their token grid, which object
categories and colours are there and how far the nearest one is, and how much free space lies
ahead. The labels are the expert's ``StepLabel.objects_in_view`` (category, colour, bearing,
distance) and ``obstacle_ahead_m`` of the recorded trajectories; the frames are the same files,
processed the same way, as the SFT samples.

    mobilevla train vision --trajectories runs/demo-quick/trajectories --out runs/vision
    mobilevla train sft --stage long ... --set sft.encoder_init=runs/vision

Output: ``encoders.safetensors`` (``rgb.*`` / ``depth.*`` encoder weights, ``heads.*``),
``vision_pretrain.json`` (the config, label vocabularies, held-out metrics), ``log.jsonl``.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

ENCODERS_FILE = "encoders.safetensors"
INFO_FILE = "vision_pretrain.json"


@dataclass
class VisionPretrainConfig:
    steps: int = 800
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.01
    modalities: tuple[str, ...] = ("rgb", "depth")
    max_distance_m: float = 6.0  # distances are regressed as d / max_distance_m (the view range)
    free_space_max_m: float = 5.0  # StepLabel.obstacle_ahead_m is measured up to 5 m
    # category / colour presence is a target for objects this close (farther ones are a few
    # pixels wide at 64 px); the nearest-object distance is regressed for every object in view
    presence_max_m: float = 4.0
    # objects narrower than this in the image (rad; 0.1 = about 4 px at 64 px) are not targets:
    # a cup across the room is a pixel, and the label would be noise
    min_width_rad: float = 0.1
    presence_pos_weight: float = 4.0  # BCE weight of the positives (about 1 in 20 targets is one)
    val_fraction: float = 0.1  # trajectories held out for the metrics
    seed: int = 0
    progress: bool = True


@dataclass
class FrameLabels:
    """Targets of one frame. C = the encoder grid's columns (left to right in the image)."""

    category: np.ndarray  # (C, n_cat) {0, 1}: a near, wide enough object of that category spans the column
    color: np.ndarray  # (C, n_col) {0, 1}
    distance: np.ndarray  # (C,) nearest object in the column, / max_distance_m (1 where none)
    has_object: np.ndarray  # (C,) {0, 1}
    free: float  # free space straight ahead / free_space_max_m, in [0, 1]


def label_vocabularies() -> tuple[list[str], list[str]]:
    """(categories, colours) the simulator's scenes use, in a fixed order."""
    from ..sim.scenes import CATALOG, COLORS, SMALL_OBJECTS

    return sorted(set(CATALOG) | set(SMALL_OBJECTS)), list(COLORS)


def column_of(bearing_rad: float, hfov_deg: float, columns: int) -> int:
    """Image column (0 = left edge) where an object at this bearing (+ = left) appears."""
    half = math.tan(math.radians(hfov_deg) / 2)
    x = 0.5 - math.tan(max(-1.5, min(1.5, bearing_rad))) / (2 * half)  # 0 left .. 1 right
    return int(min(columns - 1, max(0, math.floor(x * columns))))


def frame_labels(step, categories: Sequence[str], colors: Sequence[str], hfov_deg: float, columns: int,
                 cfg: VisionPretrainConfig, widths: dict[str, float] | None = None) -> FrameLabels:
    """``widths``: object id -> footprint width in metres (the trajectory's semantic map); an
    object then marks every column it spans, and too narrow ones are skipped."""
    cat = np.zeros((columns, len(categories)), np.float32)
    col = np.zeros((columns, len(colors)), np.float32)
    dist = np.ones(columns, np.float32)
    has = np.zeros(columns, np.float32)
    ci, ki = {c: i for i, c in enumerate(categories)}, {c: i for i, c in enumerate(colors)}
    for o in step.objects_in_view:
        half = 0.0
        if widths is not None:
            half = math.atan2(widths.get(o.object_id, 0.0) / 2, max(o.distance_m, 1e-3))
            if 2 * half < cfg.min_width_rad:
                continue
        j0, j1 = sorted((column_of(o.bearing_rad + half, hfov_deg, columns), column_of(o.bearing_rad - half, hfov_deg, columns)))
        j = column_of(o.bearing_rad, hfov_deg, columns)
        if o.distance_m <= cfg.presence_max_m:
            if o.category in ci:
                cat[j0: j1 + 1, ci[o.category]] = 1.0
            if o.color in ki:
                col[j0: j1 + 1, ki[o.color]] = 1.0
        dist[j] = min(dist[j], min(1.0, o.distance_m / cfg.max_distance_m))
        has[j] = 1.0
    free = step.obstacle_ahead_m if step.obstacle_ahead_m is not None else cfg.free_space_max_m
    return FrameLabels(cat, col, dist, has, float(min(1.0, max(0.0, free / cfg.free_space_max_m))))


class FrameSet:
    """Every frame of a list of trajectory folders, as the SFT processor prepares it, with labels."""

    def __init__(self, folders: Sequence[str | os.PathLike], model_cfg, cfg: VisionPretrainConfig, columns: int):
        from ..model.processor import _load_image, _norm_depth, _resize
        from ..sim.robots import get_robot
        from ..trajectory import Trajectory, frame_paths

        self.categories, self.colors = label_vocabularies()
        self.distance_scale, self.free_scale = cfg.max_distance_m, cfg.free_space_max_m
        S = model_cfg.image_size
        rgb, depth, labels, owner = [], [], [], []
        for k, folder in enumerate(folders):
            folder = Path(folder)
            traj = Trajectory.load(folder)
            hfov = get_robot(traj.embodiment).hfov_deg
            widths = None
            smap = folder / "semantic_map.json"
            if smap.exists():
                objs = json.loads(smap.read_text(encoding="utf-8")).get("objects", [])
                widths = {o["object_id"]: float(max(o["size"][0], o["size"][1])) for o in objs if "size" in o}
            for step in traj.steps:
                paths = frame_paths(step.step_index)
                fr, fd = folder / paths["rgb"], folder / paths["depth"]
                if not fr.exists():
                    continue
                x = torch.from_numpy(np.array(_load_image(fr)))[None].permute(0, 3, 1, 2).float() / 255.0
                rgb.append((_resize(x, S, "bilinear")[0] * 255).round().to(torch.uint8))  # (3, S, S)
                if fd.exists():
                    d = torch.from_numpy(np.load(fd, allow_pickle=False).astype(np.float32))[None, None]
                    depth.append(_resize(_norm_depth(d, model_cfg.depth_max_m), S, "area")[0].half())  # (1, S, S)
                else:
                    depth.append(torch.zeros(1, S, S, dtype=torch.half))
                labels.append(frame_labels(step, self.categories, self.colors, hfov, columns, cfg, widths))
                owner.append(k)
        if not rgb:
            raise ValueError(f"no frames found in the {len(folders)} trajectory folder(s) (expected rgb/NNNN.png files)")
        self.rgb = torch.stack(rgb)  # (N, 3, S, S) uint8
        self.depth = torch.stack(depth)  # (N, 1, S, S) float16
        self.category = torch.from_numpy(np.stack([lb.category for lb in labels]))  # (N, C, n_cat)
        self.color = torch.from_numpy(np.stack([lb.color for lb in labels]))  # (N, C, n_col)
        self.distance = torch.from_numpy(np.stack([lb.distance for lb in labels]))  # (N, C)
        self.has_object = torch.from_numpy(np.stack([lb.has_object for lb in labels]))  # (N, C)
        self.free = torch.tensor([lb.free for lb in labels])  # (N,)
        self.owner = torch.tensor(owner)  # (N,) trajectory index

    def __len__(self) -> int:
        return len(self.rgb)

    def batch(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"rgb": self.rgb[idx].float() / 255.0, "depth": self.depth[idx].float(), "category": self.category[idx],
                "color": self.color[idx], "distance": self.distance[idx], "has_object": self.has_object[idx],
                "free": self.free[idx]}


class ColumnHeads(nn.Module):
    """Per-column predictions from an encoder's token grid: (B, h*w, c) -> logits per column."""

    def __init__(self, dim: int, grid: tuple[int, int], n_cat: int, n_col: int):
        super().__init__()
        self.grid = grid
        self.norm = nn.LayerNorm(dim)
        self.column = nn.Linear(dim, n_cat + n_col + 1)  # categories, colours, distance
        self.free = nn.Linear(dim, 1)
        self.n_cat, self.n_col = n_cat, n_col

    def forward(self, tokens: torch.Tensor) -> dict[str, torch.Tensor]:
        B, N, c = tokens.shape
        h, w = self.grid
        z = self.norm(tokens).view(B, h, w, c)
        cols = self.column(z.mean(1))  # (B, w, n_cat + n_col + 1)
        return {"category": cols[..., : self.n_cat], "color": cols[..., self.n_cat: self.n_cat + self.n_col],
                "distance": torch.sigmoid(cols[..., -1]), "free": torch.sigmoid(self.free(z.mean((1, 2)))[:, 0])}


def head_losses(pred: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], with_color: bool, with_category: bool = True,
                pos_weight: float = 1.0) -> dict[str, torch.Tensor]:
    has = batch["has_object"]
    pw = torch.tensor(pos_weight)
    out = {
        "distance": (has * (pred["distance"] - batch["distance"]).abs()).sum() / has.sum().clamp(min=1.0),
        "free": (pred["free"] - batch["free"]).abs().mean(),
    }
    if with_category:
        out["category"] = F.binary_cross_entropy_with_logits(pred["category"], batch["category"], pos_weight=pw)
    if with_color:
        out["color"] = F.binary_cross_entropy_with_logits(pred["color"], batch["color"], pos_weight=pw)
    return out


@torch.no_grad()
def evaluate_heads(encoders: nn.ModuleDict, heads: nn.ModuleDict, frames: FrameSet, idx: torch.Tensor) -> dict[str, float]:
    """Held-out metrics per modality: F1 of category / colour presence per column (threshold 0.5),
    mean absolute error of the nearest-object distance and of the free space, in metres."""
    cfg_dist, cfg_free = frames.distance_scale, frames.free_scale
    out: dict[str, float] = {}
    for mod, enc in encoders.items():
        tp = {"category": 0.0, "color": 0.0}
        fp, fn = dict(tp), dict(tp)
        d_err, d_n, f_err = 0.0, 0.0, 0.0
        for s in range(0, len(idx), 256):
            b = frames.batch(idx[s: s + 256])
            p = heads[mod](enc(b[mod]))
            for key in ("category", "color") if mod == "rgb" else ():
                yhat, y = (p[key] > 0).float(), b[key]
                tp[key] += float((yhat * y).sum())
                fp[key] += float((yhat * (1 - y)).sum())
                fn[key] += float(((1 - yhat) * y).sum())
            d_err += float((b["has_object"] * (p["distance"] - b["distance"]).abs()).sum()) * cfg_dist
            d_n += float(b["has_object"].sum())
            f_err += float((p["free"] - b["free"]).abs().sum()) * cfg_free
        for key in ("category", "color") if mod == "rgb" else ():
            out[f"{mod}_{key}_f1"] = round(2 * tp[key] / max(1.0, 2 * tp[key] + fp[key] + fn[key]), 4)
        out[f"{mod}_distance_mae_m"] = round(d_err / max(1.0, d_n), 4)
        out[f"{mod}_free_mae_m"] = round(f_err / max(1, len(idx)), 4)
    return out


def pretrain_vision(cfg, trajectories: Sequence[str | os.PathLike], out_dir: str | os.PathLike,
                    vcfg: VisionPretrainConfig | None = None) -> dict[str, Any]:
    """Train the ``tiny_cnn`` RGB / depth encoders of ``cfg.model`` on the trajectories' labels;
    write ``encoders.safetensors`` and ``vision_pretrain.json`` to ``out_dir``; return the info."""
    from safetensors.torch import save_file

    from ..model.encoders import ENCODERS
    from .loop_utils import build_optimizer, build_scheduler

    vcfg = vcfg or VisionPretrainConfig()
    m = cfg.model
    mods = tuple(vcfg.modalities)
    for mod in mods:
        if mod not in ("rgb", "depth"):
            raise ValueError(f"vision pretraining: modality {mod!r} is not rgb or depth")
        name = getattr(m, f"{mod}_encoder")
        if name != "tiny_cnn":
            raise ValueError(f"vision pretraining trains tiny_cnn encoders; model.{mod}_encoder is {name!r} (pretrained already?)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(vcfg.seed)
    encoders = nn.ModuleDict({mod: ENCODERS.build("tiny_cnn", m, mod) for mod in mods})
    grid = encoders[mods[0]].grid  # (h, w) token grid; the labels are per column
    t0 = time.perf_counter()
    frames = FrameSet(trajectories, m, vcfg, grid[1])
    n_traj = int(frames.owner.max()) + 1
    g = torch.Generator().manual_seed(vcfg.seed)
    held = set(torch.randperm(n_traj, generator=g)[: max(1, round(vcfg.val_fraction * n_traj))].tolist()) if n_traj > 1 else set()
    is_val = torch.tensor([int(o) in held for o in frames.owner.tolist()])
    train_idx, val_idx = torch.nonzero(~is_val)[:, 0], torch.nonzero(is_val)[:, 0]
    heads = nn.ModuleDict({mod: ColumnHeads(encoders[mod].out_dim, grid, len(frames.categories), len(frames.colors)) for mod in mods})
    params = list(encoders.named_parameters()) + list(heads.named_parameters())
    opt = build_optimizer(params, vcfg.lr, vcfg.weight_decay)
    sched = build_scheduler(opt, vcfg.steps, 0.03, "cosine")
    log = (out_dir / "log.jsonl").open("w", encoding="utf-8")
    bar = None
    if vcfg.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=vcfg.steps, desc="vision-pretrain", unit="step", dynamic_ncols=True)
    encoders.train()
    heads.train()
    order = train_idx[torch.randperm(len(train_idx), generator=g)]
    pos = 0
    for step in range(1, vcfg.steps + 1):
        if pos + vcfg.batch_size > len(order):
            order, pos = train_idx[torch.randperm(len(train_idx), generator=g)], 0
        b = frames.batch(order[pos: pos + vcfg.batch_size])
        pos += vcfg.batch_size
        losses: dict[str, torch.Tensor] = {}
        for mod in mods:
            for k, v in head_losses(heads[mod](encoders[mod](b[mod])), b, with_color=mod == "rgb", with_category=mod == "rgb",
                                    pos_weight=vcfg.presence_pos_weight).items():
                losses[f"{mod}_{k}"] = v
        loss = sum(losses.values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for _, p in params], 1.0)
        opt.step()
        sched.step()
        if step % 20 == 0 or step == vcfg.steps:
            row = {"step": step, "loss": round(float(loss.detach()), 5), **{k: round(float(v.detach()), 5) for k, v in losses.items()}}
            log.write(json.dumps(row) + "\n")
            log.flush()
            if bar is not None:
                bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    log.close()
    encoders.eval()
    heads.eval()
    metrics = evaluate_heads(encoders, heads, frames, val_idx) if len(val_idx) else {}
    tensors = {f"{k}": v.detach().contiguous() for k, v in encoders.state_dict().items()}
    tensors.update({f"heads.{k}": v.detach().contiguous() for k, v in heads.state_dict().items()})
    tmp = out_dir / (ENCODERS_FILE + ".tmp")
    save_file(tensors, str(tmp), metadata={"format": "mobilevla-vision-pretrain"})
    os.replace(tmp, out_dir / ENCODERS_FILE)
    info = {
        "config": asdict(vcfg), "modalities": list(mods), "grid": list(grid), "image_size": m.image_size,
        "depth_max_m": m.depth_max_m, "categories": frames.categories, "colors": frames.colors,
        "frames": {"train": len(train_idx), "val": len(val_idx)}, "trajectories": n_traj,
        "val_metrics": metrics, "seconds": round(time.perf_counter() - t0, 1),
    }
    (out_dir / INFO_FILE).write_text(json.dumps(info, indent=2), encoding="utf-8")
    return info


def load_pretrained_encoders(policy, folder: str | os.PathLike) -> list[str]:
    """Copy the encoder weights of a vision-pretraining folder into ``policy.encoders``; checks
    that they were trained for this encoder and image size. Returns the modalities loaded."""
    from safetensors.torch import load_file

    folder = Path(folder)
    f, info_f = folder / ENCODERS_FILE, folder / INFO_FILE
    if not f.exists() or not info_f.exists():
        raise FileNotFoundError(f"sft.encoder_init={folder}: expected {ENCODERS_FILE} and {INFO_FILE} there (mobilevla train vision)")
    info = json.loads(info_f.read_text(encoding="utf-8"))
    m = policy.cfg.model
    if int(info.get("image_size", -1)) != m.image_size:
        raise ValueError(f"{info_f}: encoders pretrained at image_size {info.get('image_size')}, model.image_size is {m.image_size}")
    if float(info.get("depth_max_m", m.depth_max_m)) != m.depth_max_m:
        raise ValueError(f"{info_f}: depth normalised by {info.get('depth_max_m')} m, model.depth_max_m is {m.depth_max_m}")
    sd = load_file(str(f))
    loaded = []
    for mod in info["modalities"]:
        if getattr(m, f"{mod}_encoder") != "tiny_cnn":
            raise ValueError(f"{f}: holds tiny_cnn {mod} weights, model.{mod}_encoder is {getattr(m, f'{mod}_encoder')!r}")
        part = {k[len(mod) + 1:]: v for k, v in sd.items() if k.startswith(f"{mod}.")}
        missing, unexpected = policy.encoders[mod].load_state_dict(part, strict=False)
        if missing or unexpected:
            raise ValueError(f"{f}: {mod} encoder weights do not fit model.{mod}_encoder (missing {missing[:3]}, unexpected {unexpected[:3]})")
        loaded.append(mod)
    return loaded
