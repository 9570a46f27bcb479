"""`accelerate launch` with 2 CPU processes (gloo): the multi-GPU code path of SFT, run for real
on the closest stand-in this machine has (no GPU here)."""

import json
import os
import subprocess
import sys

import pytest
import torch

from mobilevla.config import load_config
from mobilevla.train.toydata import corpus, make_toy_dataset

from test_train_loops import MICRO  # noqa: E402


@pytest.mark.slow
def test_sft_under_accelerate_launch_with_two_processes(tmp_path):
    from mobilevla.model import MobileVLAPolicy

    toy = make_toy_dataset(tmp_path / "toy", per_family=2, image_size=32)
    torch.manual_seed(0)
    init = MobileVLAPolicy.build(load_config(overrides=MICRO), corpus=corpus()).save_pretrained(tmp_path / "init")
    out = tmp_path / "run"
    sets = [a for o in MICRO + ["sft.batch_size=2", "sft.max_steps=4", "sft.log_every=1", "sft.save_every=2"] for a in ("--set", o)]
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--cpu", "--num_processes", "2", "--num_machines", "1",
           "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", "29517",
           "-m", "mobilevla.cli", "train", "sft", "--stage", "action", "--data", str(toy["step"]), "--out", str(out),
           "--init", str(init), *sets]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [json.loads(l) for l in (out / "log.jsonl").read_text().splitlines()]
    assert [row["step"] for row in rows] == [1, 2, 3, 4]  # one log, written by the main process only
    assert all(torch.isfinite(torch.tensor(row["loss"])) for row in rows)
    pol = MobileVLAPolicy.from_pretrained(out / "final")  # the unwrapped model, saved once
    assert sum(p.numel() for p in pol.parameters()) == sum(p.numel() for p in MobileVLAPolicy.from_pretrained(init).parameters())
    assert (out / "checkpoints" / "step-000004").is_dir()
