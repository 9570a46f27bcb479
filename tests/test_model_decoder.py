"""The action decoder and its ablation variants: shapes, masking, gradients."""

import pytest
import torch

from mobilevla.model.config import DecoderConfig
from mobilevla.model.decoder import CONDITIONINGS, VARIANTS, build_decoder

D, K = 32, 11


def _inputs(B=3, No=5, Lr=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    h_obs = torch.randn(B, No, D, generator=g)
    h_rea = torch.randn(B, Lr, D, generator=g)
    obs_mask = torch.ones(B, No, dtype=torch.bool)
    rea_mask = torch.zeros(B, Lr, dtype=torch.bool)
    rea_mask[0, :7] = True
    rea_mask[1, :3] = True
    rea_mask[2, :1] = True
    return h_obs, obs_mask, h_rea, rea_mask


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("conditioning", CONDITIONINGS)
def test_every_variant_shapes_masking_and_gradients(variant, conditioning):
    torch.manual_seed(0)
    dec = build_decoder(D, K, DecoderConfig(variant=variant, conditioning=conditioning, num_heads=8))
    h_obs, om, h_rea, rm = _inputs()
    out = dec(h_obs, om, h_rea, rm)
    assert out.velocity.shape == (3, 3) and out.behavior_logits.shape == (3, K)
    assert torch.isfinite(out.velocity).all() and torch.isfinite(out.behavior_logits).all()
    # padding never matters: change every masked-out reasoning state
    h2 = h_rea.clone()
    h2[~rm] = 1e3 * torch.randn(int((~rm).sum()), D)
    out2 = dec(h_obs, om, h2, rm)
    torch.testing.assert_close(out2.velocity, out.velocity)
    torch.testing.assert_close(out2.behavior_logits, out.behavior_logits)
    # what is conditioned on does matter; what is not, does not
    h3 = h_rea.clone()
    h3[1, :3] += 5.0 * torch.randn(3, D)
    moved = not torch.allclose(dec(h_obs, om, h3, rm).velocity[1], out.velocity[1])
    assert moved == (conditioning != "obs")
    o3 = h_obs.clone()
    o3[0] += 5.0 * torch.randn(5, D)
    moved = not torch.allclose(dec(o3, om, h_rea, rm).velocity[0], out.velocity[0])
    assert moved == (conditioning != "reasoning")
    # gradients reach every decoder parameter
    (out.velocity.sum() + out.behavior_logits.sum()).backward()
    for n, p in dec.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, n


def test_paper_decoder_is_two_queries_one_layer_eight_heads_width_d():
    dec = build_decoder(256, K, DecoderConfig())
    assert dec.queries.shape == (2, 256)
    assert len(dec.attn) == 1 and dec.attn[0].num_heads == 8 and dec.attn[0].embed_dim == 256
    assert dec.beh_head[-1].out_features == K and dec.loc_head[-1].out_features == 3


def test_dual_query_branches_are_separate():
    torch.manual_seed(0)
    dec = build_decoder(D, K, DecoderConfig(variant="dual_query", num_heads=4))
    h_obs, om, h_rea, rm = _inputs()
    out = dec(h_obs, om, h_rea, rm)
    with torch.no_grad():
        dec.queries[1] += 1.0  # the behavior query only
    out2 = dec(h_obs, om, h_rea, rm)
    torch.testing.assert_close(out2.velocity, out.velocity)
    assert not torch.allclose(out2.behavior_logits, out.behavior_logits)


def test_row_without_any_key_gives_finite_output():
    dec = build_decoder(D, K, DecoderConfig(conditioning="reasoning", num_heads=4))
    h_obs, om, h_rea, rm = _inputs()
    rm[2] = False  # empty reasoning
    out = dec(h_obs, om, h_rea, rm)
    assert torch.isfinite(out.velocity).all() and torch.isfinite(out.behavior_logits).all()


def test_bad_config_is_named():
    with pytest.raises(ValueError, match="unknown decoder variant 'foo'"):
        build_decoder(D, K, DecoderConfig(variant="foo"))
    with pytest.raises(ValueError, match="conditioning"):
        build_decoder(D, K, DecoderConfig(conditioning="text"))
    with pytest.raises(ValueError, match="not divisible"):
        build_decoder(30, K, DecoderConfig(num_heads=8))
