"""Encoders (registry, shapes) and projectors (NaVILA 2x2 downsample, budgets)."""

import pytest
import torch

from mobilevla.model.config import ModelConfig
from mobilevla.model.encoders import ENCODERS, farthest_point_sample
from mobilevla.model.projector import DownSample2x2, ModalityProjector, NavilaDownsampleProjector, TokenPool


@pytest.mark.parametrize(
    "name,mod,x,tokens",
    [
        ("tiny_cnn", "rgb", torch.rand(2, 3, 64, 64), 16),
        ("tiny_cnn", "depth", torch.rand(2, 1, 64, 64), 16),
        ("tiny_point", "point", torch.randn(2, 300, 3), 8),
        ("point_transformer", "point", torch.randn(2, 300, 3), 8),
    ],
)
def test_builtin_encoder_shapes(name, mod, x, tokens):
    enc = ENCODERS.build(name, ModelConfig(), mod)
    z = enc(x)
    assert z.shape == (2, tokens, enc.out_dim)
    assert torch.isfinite(z).all()
    z.sum().backward()
    assert all(p.grad is not None for p in enc.parameters())


def test_point_encoder_is_permutation_invariant_and_handles_few_points():
    enc = ENCODERS.build("tiny_point", ModelConfig(), "point").eval()
    pts = torch.randn(1, 64, 3)
    perm = pts[:, torch.randperm(64)]
    # FPS starts at the point nearest the centroid, so the set of centres is order-independent
    torch.testing.assert_close(enc(pts).sort(1).values, enc(perm).sort(1).values, atol=1e-5, rtol=1e-5)
    few = enc(torch.randn(1, 3, 3))  # fewer points than tokens: zero-padded
    assert few.shape == (1, 8, enc.out_dim)


def test_fps_picks_spread_points():
    xyz = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [10, 0, 0], [-10, 0, 0]]])
    idx = farthest_point_sample(xyz, 3)[0].tolist()
    assert set(idx) == {0, 2, 3} or set(idx) == {1, 2, 3}


def test_registry_errors_name_the_options():
    with pytest.raises(KeyError, match="known: .*tiny_cnn"):
        ENCODERS.build("resnet", ModelConfig(), "rgb")
    with pytest.raises(ValueError, match="does not encode point"):
        ENCODERS.build("tiny_cnn", ModelConfig(), "point")
    with pytest.raises(ValueError, match="rgb_encoder_path"):
        ENCODERS.build("siglip", ModelConfig(), "rgb")
    with pytest.raises(ValueError, match="depth_encoder_path"):
        ENCODERS.build("depth_anything_v2", ModelConfig(), "depth")


def test_ptv3_without_pointcept_says_what_to_use():
    pytest.importorskip("torch")
    try:
        import pointcept  # noqa: F401

        pytest.skip("pointcept installed")
    except ImportError:
        pass
    with pytest.raises(ImportError, match="point_transformer"):
        ENCODERS.build("ptv3", ModelConfig(), "point")


def test_navila_downsample_concatenates_2x2_neighbourhoods():
    # grid 2x4, channel = token index: the first output token holds tokens 0, 1, 4, 5
    x = torch.arange(8.0).view(1, 8, 1)
    y = DownSample2x2((2, 4))(x)
    assert y.shape == (1, 2, 4)
    assert sorted(y[0, 0].tolist()) == [0.0, 1.0, 4.0, 5.0]
    assert sorted(y[0, 1].tolist()) == [2.0, 3.0, 6.0, 7.0]
    # odd grids are padded (NaVILA: 27x27 SigLIP patches -> 14x14 = 196 tokens)
    assert DownSample2x2((27, 27))(torch.randn(1, 729, 3)).shape == (1, 196, 12)


def test_navila_projector_parameter_names_match_mm_projector():
    p = NavilaDownsampleProjector(8, 16, (4, 4))
    assert set(p.state_dict()) == {"layers.1.weight", "layers.1.bias", "layers.2.weight", "layers.2.bias", "layers.4.weight", "layers.4.bias"}
    assert p(torch.randn(2, 16, 8)).shape == (2, 4, 16)


def test_token_pool_budgets():
    assert TokenPool(16, (8, 8))(torch.randn(2, 64, 5)).shape == (2, 16, 5)
    assert TokenPool(8, (8, 8))(torch.randn(2, 64, 5)).shape == (2, 8, 5)  # not square: 1-D pooling
    x = torch.ones(1, 64, 2)
    torch.testing.assert_close(TokenPool(4, (8, 8))(x), torch.ones(1, 4, 2))
    mp = ModalityProjector("mlp", 5, 12, 16, (8, 8))
    assert mp(torch.randn(3, 64, 5)).shape == (3, 16, 12)
    with pytest.raises(ValueError, match="unknown projector"):
        ModalityProjector("conv", 5, 12, 16, (8, 8))
