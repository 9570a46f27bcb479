"""Checkpoints: exact round trips, atomic never-overwriting writes, exact mismatch messages."""

import json

import numpy as np
import pytest
import torch
import yaml

from mobilevla.config import load_config
from mobilevla.model import CheckpointError, MobileVLAPolicy
from mobilevla.types import Observation

SMALL = ["model.hidden_size=64", "model.num_layers=2", "model.num_heads=2", "model.intermediate_size=128", "model.max_new_tokens=12"]


@pytest.fixture(scope="module")
def policy():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    pol = MobileVLAPolicy.build(load_config("tiny", overrides=SMALL), corpus=["go to the chair"])
    pol.eval()
    yield pol
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def saved(policy, tmp_path_factory):
    path = tmp_path_factory.mktemp("ck") / "ckpt"
    policy.save_pretrained(path, metadata={"step": 7})
    return path


def _obs():
    r = np.random.default_rng(0)
    return Observation(rgb=r.integers(0, 255, (2, 64, 64, 3), dtype=np.uint8), depth=r.random((2, 64, 64)).astype(np.float32))


def test_layout_and_metadata(saved, policy):
    names = {p.name for p in saved.iterdir()}
    assert {"model.safetensors", "tokenizer.json", "config.yaml", "behaviors.json", "metadata.json"} <= names
    meta = json.loads((saved / "metadata.json").read_text())
    assert meta["format"] == "mobilevla-policy" and meta["format_version"] == 1
    assert meta["param_counts"]["total"] == sum(p.numel() for p in policy.parameters())
    assert meta["user"] == {"step": 7} and meta["external"] == {}
    assert json.loads((saved / "behaviors.json").read_text()) == list(policy.vocab.names)
    assert not list(saved.parent.glob(".ckpt.tmp-*"))  # nothing left behind
    with open(saved / "model.safetensors", "rb") as fh:  # safetensors, not a pickle
        n = int.from_bytes(fh.read(8), "little")
        assert json.loads(fh.read(n))["__metadata__"]["format"] == "mobilevla-policy"


def test_exact_round_trip(saved, policy):
    loaded = MobileVLAPolicy.from_pretrained(saved)
    a, b = policy.state_dict(), loaded.state_dict()
    assert set(a) == set(b)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert loaded.tokenizer.get_vocab() == policy.tokenizer.get_vocab()
    o1, o2 = policy.act(_obs(), "go to the chair"), loaded.act(_obs(), "go to the chair")
    assert o1.raw == o2.raw and o1.action == o2.action and o1.behavior_probs == o2.behavior_probs


def test_refuses_to_overwrite(saved, policy):
    before = (saved / "model.safetensors").stat().st_mtime_ns
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        policy.save_pretrained(saved)
    assert (saved / "model.safetensors").stat().st_mtime_ns == before


def _copy(saved, tmp_path):
    import shutil

    dst = tmp_path / "copy"
    shutil.copytree(saved, dst)
    return dst


def test_shape_mismatch_is_named(saved, tmp_path):
    d = _copy(saved, tmp_path)
    cfg = yaml.safe_load((d / "config.yaml").read_text())
    cfg["model"]["intermediate_size"] = 96
    (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(CheckpointError, match=r"lm\.model\.layers\.0\.mlp\.down_proj\.weight has shape \(64, 128\), the model built from config.yaml expects \(64, 96\)"):
        MobileVLAPolicy.from_pretrained(d)


def test_missing_and_unexpected_tensors_are_named(saved, tmp_path):
    from safetensors.torch import load_file, save_file

    d = _copy(saved, tmp_path)
    sd = load_file(str(d / "model.safetensors"))
    sd.pop("decoder.queries")
    sd["decoder.extra"] = torch.zeros(2)
    save_file(sd, str(d / "model.safetensors"))
    with pytest.raises(CheckpointError) as e:
        MobileVLAPolicy.from_pretrained(d)
    assert "1 tensors missing: ['decoder.queries']" in str(e.value)
    assert "1 unexpected tensors: ['decoder.extra']" in str(e.value)


def test_vocabulary_mismatches(saved, tmp_path):
    d = _copy(saved, tmp_path)
    (d / "behaviors.json").write_text(json.dumps(["locomotion", "stop"]))
    with pytest.raises(CheckpointError, match="behaviors.json .* does not match config.yaml"):
        MobileVLAPolicy.from_pretrained(d)
    with pytest.raises(CheckpointError, match="differs from the expected"):
        MobileVLAPolicy.from_pretrained(saved, expect_behaviors=["locomotion"])


@pytest.mark.parametrize(
    "edit,msg",
    [
        (lambda d: (d / "metadata.json").unlink(), "missing \\['metadata.json'\\]"),
        (lambda d: (d / "tokenizer.json").unlink(), "missing \\['tokenizer.json'\\]"),
        (lambda d: _meta(d, format_version=2), "newer mobilevla"),
        (lambda d: _meta(d, format="other"), "format is 'other'"),
        (lambda d: (d / "model.safetensors").write_bytes(b"\x00" * 20), "cannot read safetensors"),
        (lambda d: (d / "config.yaml").write_text("model:\n  hiden_size: 3\n"), "unknown config key 'model.hiden_size'"),
    ],
)
def test_broken_checkpoints(saved, tmp_path, edit, msg):
    d = _copy(saved, tmp_path)
    edit(d)
    with pytest.raises(CheckpointError, match=msg):
        MobileVLAPolicy.from_pretrained(d)


def test_not_a_directory(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        MobileVLAPolicy.from_pretrained(tmp_path / "nope")


def _meta(d, **kw):
    m = json.loads((d / "metadata.json").read_text())
    m.update(kw)
    (d / "metadata.json").write_text(json.dumps(m))


def test_a_small_checkpoint_reloads_as_small_with_identical_outputs(tmp_path):
    """The policy is rebuilt from its own PolicyConfig in config.yaml, with its preset's model
    (small: hidden 256, 4 layers), not from the whole-system config or the tiny preset."""
    from dataclasses import replace

    from mobilevla.model.config import policy_config

    base = policy_config("small")
    cfg = replace(base, model=replace(base.model, max_new_tokens=6))
    pol = MobileVLAPolicy.build(cfg, corpus=["go to the chair", "turn left at the sofa"]).eval()
    loaded = MobileVLAPolicy.from_pretrained(pol.save_pretrained(tmp_path / "small"))
    assert loaded.cfg == cfg and (loaded.cfg.model.hidden_size, loaded.cfg.model.num_layers) == (256, 4)
    assert json.loads((tmp_path / "small" / "metadata.json").read_text())["preset"] == "small"
    a, b = pol.state_dict(), loaded.state_dict()
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    o1, o2 = pol.act(_obs(), "go to the chair"), loaded.act(_obs(), "go to the chair")
    assert o1.raw == o2.raw and o1.action == o2.action and o1.behavior_probs == o2.behavior_probs


def test_a_whole_system_config_checkpoint_loads_its_policy_sections(saved):
    """A checkpoint whose config.yaml is the whole-system config (training runs, older
    checkpoints) keeps those sections as its record; the policy reads only its own."""
    from mobilevla.model.config import PolicyConfig

    text = yaml.safe_load((saved / "config.yaml").read_text())
    assert {"sft", "grpo", "sim", "model", "behaviors"} <= set(text)
    pol = MobileVLAPolicy.from_pretrained(saved)
    assert type(pol.cfg) is PolicyConfig and pol.cfg.model.hidden_size == 64 and pol.cfg.preset == "tiny"


def test_an_unknown_preset_is_named_not_replaced_by_tiny(saved, tmp_path):
    d = _copy(saved, tmp_path)
    cfg = yaml.safe_load((d / "config.yaml").read_text())
    cfg["preset"] = "smal"
    (d / "config.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(CheckpointError, match=r"config.yaml: unknown model preset 'smal'.*'small'"):
        MobileVLAPolicy.from_pretrained(d)


def test_every_config_preset_has_its_model_preset():
    from mobilevla.config import PRESETS
    from mobilevla.model.config import MODEL_PRESETS

    assert PRESETS.names() == MODEL_PRESETS.names() == ["tiny", "small", "navila-8b"]
    for name in PRESETS.names():
        assert load_config(name).model == MODEL_PRESETS.get(name)
