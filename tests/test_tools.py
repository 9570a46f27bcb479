"""The diagnosis tools in tools/: they start, and they read a run's episodes from its own
experiment (split, episode count, suite shape), not from a fixed one."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import asdict, replace
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parents[1] / "tools"


@pytest.mark.parametrize("tool", ["far_stops.py", "target_naming.py", "goal_claims.py", "random_update.py"])
def test_a_tool_without_arguments_prints_its_usage(tool):
    r = subprocess.run([sys.executable, str(TOOLS / tool)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert f"python tools/{tool}" in r.stderr or "usage:" in r.stderr


def test_stop_claims_usage_and_a_folder_that_is_not_an_eval_run(tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, str(TOOLS / "stop_claims.py"), *args], capture_output=True, text=True, timeout=120)

    for args, rc in (((), 2), (("--help",), 0), (("-h",), 0), (("--bogus",), 2)):
        r = run(*args)
        assert r.returncode == rc and "python tools/stop_claims.py" in r.stderr, (args, r.stderr[-2000:])
    (tmp_path / "config.json").write_text("{}", encoding="utf-8")
    r = run(str(tmp_path))
    assert r.returncode == 2 and f"{tmp_path}: no episodes.jsonl" in r.stderr and not r.stdout


def _run_folder(tmp_path: Path, experiment=None) -> Path:
    run = tmp_path / "run"
    logs = run / "eval" / "model-decoder-r2r-f0"
    logs.mkdir(parents=True)
    (logs / "episodes.jsonl").write_text(json.dumps({"episode_id": "r2r-1", "success": False}) + "\n", encoding="utf-8")
    if experiment is not None:
        (run / "demo_config.json").write_text(json.dumps({"preset": asdict(experiment)}), encoding="utf-8")
    return run


def test_decoder_episodes_come_from_the_runs_own_experiment(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(TOOLS))
    from demo_logs import decoder_episodes

    from mobilevla.experiments.episodes import tiny_vln_episodes
    from mobilevla.experiments.presets import PRESETS

    exp = replace(PRESETS["smoke"], eval_split="test", eval_episodes=2)
    (f, rec, spec), = decoder_episodes(str(_run_folder(tmp_path / "a", exp)))
    assert rec["episode_id"] == "r2r-1" and f.name == "episodes.jsonl"
    assert spec == tiny_vln_episodes("r2r", "test", 1, exp)[0].spec and spec.split == "test"
    # a run folder without demo_config.json: the quick experiment on val_unseen
    (_, _, old), = decoder_episodes(str(_run_folder(tmp_path / "b")))
    assert old.split == "val_unseen" and old.instruction != spec.instruction
    with pytest.raises(FileNotFoundError, match="no eval/model-decoder-r2r-f"):
        list(decoder_episodes(str(tmp_path / "empty")))


def test_random_update_moves_each_changed_tensor_by_its_own_norm(tmp_path, monkeypatch, capsys):
    import torch

    from mobilevla.config import load_config
    from mobilevla.model import MobileVLAPolicy
    from mobilevla.train.toydata import corpus

    monkeypatch.syspath_prepend(str(TOOLS))
    from random_update import main

    micro = ["model.hidden_size=32", "model.num_layers=1", "model.num_heads=2", "model.intermediate_size=64",
             "model.vocab_size=300", "model.image_size=32", "model.rgb_frames=1", "model.rgb_tokens=2",
             "model.depth_tokens=2", "model.point_tokens=2", "model.num_points=32", "model.max_seq_len=128"]
    pol = MobileVLAPolicy.build(load_config(overrides=micro), corpus=corpus())
    start = pol.save_pretrained(tmp_path / "start")
    sd = pol.state_dict()
    names = [k for k, v in sd.items() if v.is_floating_point() and v.numel() > 1]
    a, b = names[0], names[-1]
    with torch.no_grad():  # a "trained" policy: two tensors moved, by different amounts
        sd[a].add_(0.01)
        sd[b].mul_(1.5)
    trained = pol.save_pretrained(tmp_path / "trained")
    assert main([str(start), str(trained), str(tmp_path / "out"), "--seed", "3"]) == 0
    s0, s1 = MobileVLAPolicy.from_pretrained(start).state_dict(), MobileVLAPolicy.from_pretrained(trained).state_dict()
    out = MobileVLAPolicy.from_pretrained(tmp_path / "out").state_dict()
    total = sum(float((s1[k] - s0[k]).double().norm() ** 2) for k in (a, b)) ** 0.5
    assert f"total norm {total:.4g} " in capsys.readouterr().out  # the trained move's norm, as printed
    for k in (a, b):
        want, got = (s1[k] - s0[k]).norm(), (out[k] - s0[k]).norm()
        assert torch.isclose(got, want, rtol=1e-4), (k, got, want)
        assert not torch.allclose(out[k], s1[k])  # another direction
    assert all(torch.equal(out[k], s0[k]) for k in s0 if k not in (a, b))
    main([str(start), str(trained), str(tmp_path / "again"), "--seed", "3"])
    again = MobileVLAPolicy.from_pretrained(tmp_path / "again").state_dict()
    assert all(torch.equal(again[k], out[k]) for k in out)  # seeded
    main([str(start), str(trained), str(tmp_path / "back"), "--reverse"])
    back = MobileVLAPolicy.from_pretrained(tmp_path / "back").state_dict()
    for k in (a, b):  # the trained move turned back: START - (TRAINED - START)
        assert torch.allclose(back[k] - s0[k], s0[k] - s1[k], atol=1e-6), k
    assert all(torch.equal(back[k], s0[k]) for k in s0 if k not in (a, b))
