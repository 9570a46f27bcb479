"""Configuration: presets, YAML, dotted overrides, strict keys with suggestions."""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml

from mobilevla.config import PRESETS, load_config, save_config, to_dict
from mobilevla.configuration import ConfigError


def test_presets_hold_the_papers_hyperparameters():
    cfg = load_config("tiny")
    assert (cfg.sft.lr, cfg.sft.weight_decay, cfg.sft.warmup_ratio, cfg.sft.epochs) == (2e-4, 0.01, 0.03, 3)
    assert (cfg.sft.lambda_omega, cfg.sft.lambda_loc, cfg.sft.lambda_beh) == (0.5, 1.0, 1.0)
    g = cfg.grpo
    assert (g.num_generations, g.inputs_per_update, g.steps, g.lr, g.beta, g.clip_eps) == (8, 5, 1000, 1e-6, 0.04, 0.2)
    assert (g.lambda_mov, g.lambda_beh, g.lambda_fmt, g.s_v, g.s_omega) == (1.0, 1.0, 0.2, 1.0, 1.0)
    assert cfg.model.decoder.num_heads == 8 and cfg.model.decoder.variant == "dual_query"
    full = load_config("navila-8b")
    assert full.model.hidden_size == 4096 and full.model.freeze_encoders
    assert (full.model.lora.enabled, full.model.lora.r, full.model.lora.alpha) == (True, 16, 32)
    assert set(full.model.lora.target_modules) == {"q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"}


def test_unknown_preset_suggests():
    with pytest.raises(ConfigError, match="did you mean 'tiny'"):
        load_config("tiyn")
    with pytest.raises(ConfigError, match="navila-8b"):
        PRESETS.get("navila8b")


def test_overrides_and_typos():
    cfg = load_config("tiny", overrides=["sft.lr=1e-4", "model.decoder.variant=mean_pool_mlp", "behaviors=[stop, locomotion]"])
    assert cfg.sft.lr == 1e-4 and cfg.model.decoder.variant == "mean_pool_mlp"
    assert cfg.behaviors == ["stop", "locomotion"]
    with pytest.raises(ConfigError, match=r"unknown config key 'sft.lrr' \(did you mean 'lr'\?\)"):
        load_config("tiny", overrides=["sft.lrr=1"])
    with pytest.raises(ConfigError, match="did you mean 'model'"):
        load_config("tiny", overrides=["modle.hidden_size=8"])
    with pytest.raises(ConfigError, match="sft.epochs: must be an integer"):
        load_config("tiny", overrides=["sft.epochs=two"])
    with pytest.raises(ConfigError, match="must look like"):
        load_config("tiny", overrides=["sft.lr"])
    with pytest.raises(ConfigError, match="sim"):
        load_config("tiny", overrides=["sim.robot=spot"])  # __post_init__ check surfaces with its key


def test_yaml_round_trip(tmp_path):
    cfg = load_config("tiny", overrides=["seed=7", "grpo.epochs_per_batch=2"])
    p = save_config(cfg, tmp_path / "config.yaml")
    again = load_config("tiny", p)
    assert to_dict(again) == to_dict(cfg)
    (tmp_path / "partial.yaml").write_text("sft:\n  batch_size: 3\n")
    assert load_config("tiny", tmp_path / "partial.yaml").sft.batch_size == 3
    (tmp_path / "bad.yaml").write_text("sft:\n  batchsize: 3\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: unknown config key 'sft.batchsize' \(did you mean 'batch_size'\?\)"):
        load_config("tiny", tmp_path / "bad.yaml")
    with pytest.raises(ConfigError, match="not found"):
        load_config("tiny", tmp_path / "missing.yaml")


def test_cli_config_show_and_errors():
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "config", "show", "--preset", "navila-8b", "sft.lr=3e-4"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    data = yaml.safe_load(r.stdout)
    assert data["sft"]["lr"] == 3e-4 and data["model"]["hidden_size"] == 4096
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "config", "show", "sft.lrr=1"], capture_output=True, text=True)
    assert r.returncode == 2 and "did you mean 'lr'" in r.stderr
