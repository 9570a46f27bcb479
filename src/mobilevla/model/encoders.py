"""Modality encoders, in a registry: ``ENCODERS[name](cfg, modality) -> Encoder``.

Every encoder maps a batch of one modality to tokens ``(B, N_m, d_m)`` and exposes
``out_dim`` (d_m) and ``grid`` (the (h, w) token grid when tokens form one, else None).

Inputs (what the processor produces):
  rgb:   (B, 3, S, S) float in [0, 1] (one frame; the policy folds history frames into B)
  depth: (B, 1, S, S) float in [0, 1] (metres / depth_max_m, 0 = invalid)
  point: (B, N, C)    float, xyz in metres (+ extra channels)

Names: tiny_cnn (rgb, depth), tiny_point, point_transformer (built-in), siglip
(``SiglipVisionModel``), depth_anything_v2 (``DepthAnythingForDepthEstimation`` backbone
features), ptv3 (Pointcept's PointTransformerV3, only when ``pointcept`` is importable).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import ModelConfig

MODALITIES = ("rgb", "depth", "point")


class Encoder(nn.Module):
    out_dim: int
    grid: tuple[int, int] | None = None
    pretrained: bool = False  # weights come from an external directory (not saved by default)


class EncoderRegistry:
    def __init__(self) -> None:
        self._f: dict[str, tuple[Callable[[ModelConfig, str], Encoder], tuple[str, ...]]] = {}

    def register(self, name: str, modalities: tuple[str, ...]):
        def deco(fn):
            self._f[name] = (fn, modalities)
            return fn

        return deco

    def names(self, modality: str | None = None) -> list[str]:
        return [n for n, (_, m) in self._f.items() if modality is None or modality in m]

    def build(self, name: str, cfg: ModelConfig, modality: str) -> Encoder:
        if name not in self._f:
            raise KeyError(f"unknown {modality} encoder {name!r}; known: {self.names(modality)}")
        fn, mods = self._f[name]
        if modality not in mods:
            raise ValueError(f"encoder {name!r} does not encode {modality}; {modality} encoders: {self.names(modality)}")
        return fn(cfg, modality)

    def __contains__(self, name: str) -> bool:
        return name in self._f


ENCODERS = EncoderRegistry()


# ------------------------------------------------------------------------------ tiny CNN
class TinyCNN(Encoder):
    """Four stride-2 conv blocks: (B, C, S, S) -> (B, (S/16)^2, 128)."""

    def __init__(self, in_ch: int, image_size: int, width: int = 32):
        super().__init__()
        chans = [in_ch, width, width * 2, width * 4, width * 4]
        layers: list[nn.Module] = []
        for a, b in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv2d(a, b, 3, stride=2, padding=1), nn.GroupNorm(8, b), nn.GELU()]
        self.net = nn.Sequential(*layers)
        self.out_dim = chans[-1]
        g = max(1, math.ceil(image_size / 16))
        self.grid = (g, g)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.net(x)  # (B, c, h, w)
        return f.flatten(2).transpose(1, 2)  # (B, h*w, c)


@ENCODERS.register("tiny_cnn", ("rgb", "depth"))
def _tiny_cnn(cfg: ModelConfig, modality: str) -> Encoder:
    return TinyCNN(3 if modality == "rgb" else 1, cfg.image_size)


# ------------------------------------------------------------------------------ points
def farthest_point_sample(xyz: torch.Tensor, k: int) -> torch.Tensor:
    """Deterministic FPS starting at the point nearest the centroid. (B, N, 3) -> idx (B, k)."""
    B, N, _ = xyz.shape
    k = min(k, N)
    idx = torch.empty(B, k, dtype=torch.long, device=xyz.device)
    centre = xyz.mean(1, keepdim=True)
    far = ((xyz - centre) ** 2).sum(-1).argmin(-1)  # (B,)
    dist = torch.full((B, N), float("inf"), device=xyz.device)
    ar = torch.arange(B, device=xyz.device)
    for i in range(k):
        idx[:, i] = far
        d = ((xyz - xyz[ar, far].unsqueeze(1)) ** 2).sum(-1)  # (B, N)
        dist = torch.minimum(dist, d)
        far = dist.argmax(-1)
    return idx


class PointGroupEncoder(Encoder):
    """PointNet-style set abstraction: per-point MLP, FPS centres, max-pool per nearest centre.

    (B, N, C) -> (B, K, width); K = the point token budget. With ``transformer_layers`` > 0 a
    small transformer over the K group tokens follows (the built-in point transformer).
    """

    def __init__(self, in_ch: int, num_groups: int, width: int = 128, transformer_layers: int = 0, heads: int = 4):
        super().__init__()
        self.k = num_groups
        self.point_mlp = nn.Sequential(nn.Linear(in_ch + 3, 64), nn.GELU(), nn.Linear(64, width))
        self.pos = nn.Sequential(nn.Linear(3, width), nn.GELU(), nn.Linear(width, width))
        self.transformer = (
            nn.TransformerEncoder(
                nn.TransformerEncoderLayer(width, heads, width * 2, dropout=0.0, batch_first=True, norm_first=True),
                transformer_layers,
                enable_nested_tensor=False,
            )
            if transformer_layers > 0
            else None
        )
        self.out_dim = width

    def forward(self, pts: torch.Tensor) -> torch.Tensor:
        xyz = pts[..., :3]  # (B, N, 3)
        B, N, _ = xyz.shape
        ar = torch.arange(B, device=pts.device)[:, None]
        cidx = farthest_point_sample(xyz, self.k)  # (B, K)
        centres = xyz[ar, cidx]  # (B, K, 3)
        assign = torch.cdist(xyz, centres).argmin(-1)  # (B, N)
        local = xyz - centres[ar, assign]  # (B, N, 3) offset to own centre
        f = self.point_mlp(torch.cat([pts, local], -1))  # (B, N, w)
        K = centres.shape[1]
        out = torch.full((B, K, f.shape[-1]), -1e4, dtype=f.dtype, device=f.device)
        out = out.scatter_reduce(1, assign[..., None].expand_as(f), f, reduce="amax", include_self=True)
        out = torch.where(out <= -1e4, torch.zeros_like(out), out)  # an empty group -> 0
        tokens = out + self.pos(centres)  # (B, K, w)
        if K < self.k:  # fewer points than groups: pad with zeros
            tokens = F.pad(tokens, (0, 0, 0, self.k - K))
        if self.transformer is not None:
            tokens = self.transformer(tokens)
        return tokens


@ENCODERS.register("tiny_point", ("point",))
def _tiny_point(cfg: ModelConfig, modality: str) -> Encoder:
    return PointGroupEncoder(cfg.point_channels, cfg.point_tokens, width=128)


@ENCODERS.register("point_transformer", ("point",))
def _point_transformer(cfg: ModelConfig, modality: str) -> Encoder:
    enc = PointGroupEncoder(cfg.point_channels, cfg.point_tokens, width=256, transformer_layers=4, heads=8)
    if cfg.point_encoder_path:
        _load_local_state(enc, cfg.point_encoder_path, "point_encoder_path")
        enc.pretrained = True
    return enc


class PTv3Encoder(Encoder):
    """Pointcept's Point Transformer V3; features of the encoder pooled to K tokens by FPS."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        from pointcept.models.point_transformer_v3 import PointTransformerV3  # type: ignore

        self.net = PointTransformerV3(in_channels=cfg.point_channels, enc_mode=True)
        self.k = cfg.point_tokens
        self.grid_size = 0.02
        self.out_dim = int(self.net.enc[-1].__dict__.get("channels", 512)) if hasattr(self.net, "enc") else 512

    def forward(self, pts: torch.Tensor) -> torch.Tensor:
        B, N, C = pts.shape
        data = {
            "coord": pts[..., :3].reshape(-1, 3),
            "feat": pts.reshape(-1, C),
            "grid_size": self.grid_size,
            "offset": torch.arange(1, B + 1, device=pts.device) * N,
        }
        point = self.net(data)
        feat, coord, batch = point.feat, point.coord, point.batch
        out = []
        for b in range(B):
            fb, cb = feat[batch == b], coord[batch == b]
            idx = farthest_point_sample(cb[None], self.k)[0]
            assign = torch.cdist(cb, cb[idx]).argmin(-1)
            tok = torch.zeros(len(idx), fb.shape[-1], dtype=fb.dtype, device=fb.device).index_reduce_(
                0, assign, fb, "amax", include_self=False
            )
            out.append(F.pad(tok, (0, 0, 0, self.k - len(idx))))
        return torch.stack(out)


@ENCODERS.register("ptv3", ("point",))
def _ptv3(cfg: ModelConfig, modality: str) -> Encoder:
    try:
        import pointcept  # noqa: F401
    except ImportError:
        raise ImportError(
            "point_encoder='ptv3' needs Pointcept (https://github.com/Pointcept/Pointcept) installed; "
            "it is not importable here. Use point_encoder='point_transformer' (built-in) instead."
        ) from None
    enc = PTv3Encoder(cfg)
    if cfg.point_encoder_path:
        _load_local_state(enc.net, cfg.point_encoder_path, "point_encoder_path")
        enc.pretrained = True
    return enc


def _load_local_state(module: nn.Module, path: str, field: str) -> None:
    from safetensors.torch import load_file

    p = Path(path)
    f = p / "model.safetensors" if p.is_dir() else p
    if not f.exists():
        raise FileNotFoundError(f"model.{field}={path!r}: no safetensors file at {f}")
    missing, unexpected = module.load_state_dict(load_file(str(f)), strict=False)
    if missing or unexpected:
        raise ValueError(f"model.{field}={path!r}: missing tensors {missing[:5]}, unexpected {unexpected[:5]}")


# ------------------------------------------------------------------------------ SigLIP
class SiglipEncoder(Encoder):
    """``SiglipVisionModel`` patch tokens (last hidden state): (B,3,S,S) -> (B, (S/p)^2, d_v)."""

    def __init__(self, model):
        super().__init__()
        self.model = model
        c = model.config
        self.out_dim = c.hidden_size
        g = c.image_size // c.patch_size
        self.grid = (g, g)
        self.image_size = c.image_size
        self.pretrained = True
        # SigLIP normalisation: mean = std = 0.5
        self.register_buffer("mean", torch.full((1, 3, 1, 1), 0.5), persistent=False)
        self.register_buffer("std", torch.full((1, 3, 1, 1), 0.5), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.image_size:
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        x = (x - self.mean) / self.std
        dtype = next(self.model.parameters()).dtype
        return self.model(pixel_values=x.to(dtype)).last_hidden_state  # (B, N, d_v)


def resolve_siglip_path(cfg: ModelConfig) -> str:
    if cfg.rgb_encoder_path:
        return cfg.rgb_encoder_path
    from .backbone import navila_layout

    lay = navila_layout(cfg.backbone)
    if lay is not None and lay["vision_tower"] is not None:
        return str(lay["vision_tower"])
    raise ValueError(
        "rgb_encoder='siglip' needs model.rgb_encoder_path (a local SigLIP directory) or a NaVILA "
        f"backbone directory with vision_tower/; model.backbone={cfg.backbone!r} has none"
    )


@ENCODERS.register("siglip", ("rgb",))
def _siglip(cfg: ModelConfig, modality: str) -> Encoder:
    from transformers import SiglipVisionModel

    path = resolve_siglip_path(cfg)
    model = SiglipVisionModel.from_pretrained(path, local_files_only=True, dtype=_dtype(cfg))
    return SiglipEncoder(model)


# ------------------------------------------------------------------------------ Depth Anything V2
class DepthAnythingEncoder(Encoder):
    """The DINOv2 backbone of ``DepthAnythingForDepthEstimation``: patch tokens of its last
    feature map. The depth map (replicated to 3 channels) is the input, so the encoder sees the
    sensed geometry rather than re-estimating it from RGB (our reading of the paper)."""

    def __init__(self, model):
        super().__init__()
        self.backbone = model.backbone
        bc = model.config.backbone_config
        self.patch = bc.patch_size
        self.image_size = getattr(bc, "image_size", 518)
        self.out_dim = bc.hidden_size
        g = self.image_size // self.patch
        self.grid = (g, g)
        self.pretrained = True
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, d: torch.Tensor) -> torch.Tensor:
        x = d.expand(-1, 3, -1, -1)
        if x.shape[-1] != self.image_size:
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        x = (x - self.mean) / self.std
        dtype = next(self.backbone.parameters()).dtype
        fm = self.backbone(pixel_values=x.to(dtype)).feature_maps[-1]
        if fm.dim() == 4:  # (B, C, h, w)
            return fm.flatten(2).transpose(1, 2)
        n = self.grid[0] * self.grid[1]
        return fm[:, -n:]  # (B, N(+cls), C) -> drop the CLS token


@ENCODERS.register("depth_anything_v2", ("depth",))
def _depth_anything(cfg: ModelConfig, modality: str) -> Encoder:
    from transformers import DepthAnythingForDepthEstimation

    if not cfg.depth_encoder_path:
        raise ValueError(
            "depth_encoder='depth_anything_v2' needs model.depth_encoder_path, a local directory of "
            "a DepthAnythingForDepthEstimation checkpoint (e.g. depth-anything/Depth-Anything-V2-Small-hf)"
        )
    model = DepthAnythingForDepthEstimation.from_pretrained(cfg.depth_encoder_path, local_files_only=True, dtype=_dtype(cfg))
    return DepthAnythingEncoder(model)


def _dtype(cfg: ModelConfig) -> torch.dtype:
    return {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[cfg.torch_dtype]


def build_encoders(cfg: ModelConfig) -> nn.ModuleDict:
    names = {"rgb": cfg.rgb_encoder, "depth": cfg.depth_encoder, "point": cfg.point_encoder}
    return nn.ModuleDict({m: ENCODERS.build(n, cfg, m) for m, n in names.items()})
