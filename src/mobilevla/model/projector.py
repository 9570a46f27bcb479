"""Per-modality projectors P_m: R^{d_m} -> R^d, token budgets, modality-type embeddings."""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

MODALITY_IDS = {"rgb": 1, "depth": 2, "point": 3}  # token_type ids; 0 is text


class TokenPool(nn.Module):
    """Pool tokens to a budget: adaptive average over the 2-D grid when the tokens form one and
    the budget is a square, else adaptive average along the sequence. (B, N, c) -> (B, n, c)."""

    def __init__(self, budget: int, grid: tuple[int, int] | None):
        super().__init__()
        self.budget = budget
        self.grid = grid
        s = int(round(math.sqrt(budget)))
        self.square = s * s == budget and grid is not None
        self.side = s

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, c = x.shape
        if N == self.budget:
            return x
        if self.square and self.grid is not None and self.grid[0] * self.grid[1] == N:
            g = x.transpose(1, 2).reshape(B, c, *self.grid)
            return F.adaptive_avg_pool2d(g, self.side).flatten(2).transpose(1, 2)
        return F.adaptive_avg_pool1d(x.transpose(1, 2), self.budget).transpose(1, 2)


class MLPProjector(nn.Module):
    """Linear-GELU-Linear, applied per token: (B, N, d_m) -> (B, N, d)."""

    def __init__(self, d_in: int, d: int):
        super().__init__()
        self.layers = nn.Sequential(nn.Linear(d_in, d), nn.GELU(), nn.Linear(d, d))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class DownSample2x2(nn.Module):
    """NaVILA / VILA ``DownSampleBlock``: concatenate each 2x2 patch neighbourhood
    (the grid padded to even sides): (B, h*w, c) -> (B, ceil(h/2)*ceil(w/2), 4c)."""

    def __init__(self, grid: tuple[int, int]):
        super().__init__()
        self.grid = grid

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, N, c = x.shape
        h, w = self.grid
        x = x.reshape(B, h, w, c)
        if h % 2 or w % 2:
            x = F.pad(x, (0, 0, 0, w % 2, 0, h % 2))
            h, w = h + h % 2, w + w % 2
        x = x.reshape(B, h, w // 2, 2 * c)  # merge horizontal pairs
        x = x.permute(0, 2, 1, 3).reshape(B, w // 2, h // 2, 4 * c)  # then vertical pairs
        x = x.permute(0, 2, 1, 3).reshape(B, (h // 2) * (w // 2), 4 * c)
        return x


class NavilaDownsampleProjector(nn.Module):
    """NaVILA's ``mlp_downsample`` projector. Parameter names match its ``mm_projector/``
    checkpoint (``layers.1`` LayerNorm, ``layers.2`` / ``layers.4`` Linear), so those weights
    load directly. (B, h*w, d_v) -> (B, ceil(h/2)*ceil(w/2), d)."""

    def __init__(self, d_in: int, d: int, grid: tuple[int, int]):
        super().__init__()
        self.layers = nn.Sequential(
            DownSample2x2(grid), nn.LayerNorm(4 * d_in), nn.Linear(4 * d_in, d), nn.GELU(), nn.Linear(d, d)
        )
        self.out_grid = ((grid[0] + 1) // 2, (grid[1] + 1) // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class ModalityProjector(nn.Module):
    """Encoder tokens -> budgeted tokens in the backbone width, with the modality-type (and, for
    RGB, frame) embedding added. Pooling happens before the MLP projector (cheaper) and after the
    NaVILA projector (whose weights expect the full patch grid)."""

    def __init__(self, kind: str, d_in: int, d: int, budget: int, grid: tuple[int, int] | None):
        super().__init__()
        self.kind = kind
        if kind == "navila_downsample":
            if grid is None:
                raise ValueError("the navila_downsample projector needs an encoder with a square token grid")
            self.proj = NavilaDownsampleProjector(d_in, d, grid)
            self.pool_before, self.pool_after = None, TokenPool(budget, self.proj.out_grid)
        elif kind == "mlp":
            self.proj = MLPProjector(d_in, d)
            self.pool_before, self.pool_after = TokenPool(budget, grid), None
        else:
            raise ValueError(f"unknown projector {kind!r}; expected 'mlp' or 'navila_downsample'")

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if self.pool_before is not None:
            z = self.pool_before(z)
        z = self.proj(z)
        if self.pool_after is not None:
            z = self.pool_after(z)
        return z  # (B, budget, d)
