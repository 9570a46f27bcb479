"""Vision pretraining of the tiny encoders on real simulator trajectories (train.vision_pretrain)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
import torch
import yaml

from mobilevla.config import load_config
from mobilevla.trajectory import ObjectInView, StepLabel
from mobilevla.types import Pose2D, TaskAction
from mobilevla.train.vision_pretrain import (
    ENCODERS_FILE,
    INFO_FILE,
    VisionPretrainConfig,
    column_of,
    frame_labels,
    label_vocabularies,
    load_pretrained_encoders,
    pretrain_vision,
)

from test_train_loops import MICRO  # noqa: E402  (the micro-sized tiny preset)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """Expert trajectories and their CoT dataset from the data engine's smoke preset."""
    out = tmp_path_factory.mktemp("vision") / "smoke"
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "data", "generate", "--record", "smoke", "--out", str(out), "--no-progress"],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    trajs = sorted(str(d) for d in (out / "trajectories").iterdir() if (d / "trajectory.json").exists())
    return out, trajs


def test_column_of_follows_the_camera_convention():
    # bearing + is to the left: left objects land in the first columns
    assert column_of(0.0, 60.0, 4) in (1, 2)
    assert column_of(math.radians(25), 60.0, 4) == 0
    assert column_of(math.radians(-25), 60.0, 4) == 3
    assert column_of(math.radians(80), 60.0, 4) == 0  # outside the view: clamped to the edge


def _step(objs, free=1.0):
    return StepLabel(step_index=0, pose=Pose2D(0, 0, 0), action=TaskAction(0, 0, 0, "locomotion"),
                     objects_in_view=objs, obstacle_ahead_m=free)


def test_frame_labels_mark_spanned_columns_and_skip_tiny_or_far_objects():
    cats, cols = label_vocabularies()
    cfg = VisionPretrainConfig()
    near = ObjectInView("sofa_0", "sofa", "red", "living_room", 0.0, 1.0)  # 2 m wide at 1 m: spans the view
    cup = ObjectInView("cup_1", "cup", "blue", "kitchen", 0.3, 3.0)  # 8 cm at 3 m: a pixel
    far = ObjectInView("bed_2", "bed", "white", "bedroom", -0.3, 5.0)
    lb = frame_labels(_step([near, cup, far], free=2.5), cats, cols, 60.0, 4, cfg,
                      widths={"sofa_0": 2.0, "cup_1": 0.08, "bed_2": 2.0})
    sofa, red = cats.index("sofa"), cols.index("red")
    assert lb.category[:, sofa].tolist() == [1, 1, 1, 1] and lb.color[:, red].tolist() == [1, 1, 1, 1]
    assert lb.category[:, cats.index("cup")].sum() == 0 and lb.color[:, cols.index("blue")].sum() == 0
    # the far bed: no presence target (beyond presence_max_m), but its distance is regressed
    assert lb.category[:, cats.index("bed")].sum() == 0
    assert column_of(-0.3, 60.0, 4) == 3 and column_of(0.0, 60.0, 4) == 2 and column_of(0.3, 60.0, 4) == 0
    assert lb.distance.tolist() == pytest.approx([1.0, 1.0, 1.0 / 6.0, 5.0 / 6.0])  # nearest per centre column, / 6 m
    assert lb.has_object.tolist() == [0, 0, 1, 1]  # the cup is skipped altogether
    assert lb.free == pytest.approx(0.5)


def test_pretraining_learns_writes_and_loads(smoke, tmp_path):
    from mobilevla.model.policy import MobileVLAPolicy

    _, trajs = smoke
    torch.set_num_threads(1)
    cfg = load_config(overrides=MICRO)
    v = VisionPretrainConfig(steps=60, batch_size=16, lr=3e-3, progress=False)
    info = pretrain_vision(cfg, trajs, tmp_path / "vis", v)
    assert (tmp_path / "vis" / ENCODERS_FILE).is_file()
    saved = json.loads((tmp_path / "vis" / INFO_FILE).read_text())
    assert saved["image_size"] == 32 and saved["modalities"] == ["rgb", "depth"] and saved["grid"] == [2, 2]
    assert info["frames"]["train"] > 50 and info["frames"]["val"] > 0
    assert {"rgb_category_f1", "rgb_color_f1", "rgb_distance_mae_m", "depth_free_mae_m"} <= set(info["val_metrics"])
    rows = [json.loads(line) for line in (tmp_path / "vis" / "log.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 60 and rows[-1]["loss"] < 0.8 * rows[0]["loss"], (rows[0], rows[-1])

    pol = MobileVLAPolicy.build(cfg, corpus=["walk to the red chair", "turn left"])
    before = pol.encoders["rgb"].net[0].weight.clone()
    assert load_pretrained_encoders(pol, tmp_path / "vis") == ["rgb", "depth"]
    from safetensors.torch import load_file

    sd = load_file(str(tmp_path / "vis" / ENCODERS_FILE))
    assert torch.equal(pol.encoders["rgb"].net[0].weight, sd["rgb.net.0.weight"])
    assert not torch.equal(before, sd["rgb.net.0.weight"])


def test_load_errors_name_the_file_and_the_mismatch(smoke, tmp_path):
    from mobilevla.model.policy import MobileVLAPolicy

    _, trajs = smoke
    cfg = load_config(overrides=MICRO)
    pol = MobileVLAPolicy.build(cfg, corpus=["go"])
    with pytest.raises(FileNotFoundError, match="sft.encoder_init=.*empty"):
        (tmp_path / "empty").mkdir()
        load_pretrained_encoders(pol, tmp_path / "empty")
    pretrain_vision(cfg, trajs[:1], tmp_path / "v", VisionPretrainConfig(steps=2, batch_size=4, progress=False))
    other = MobileVLAPolicy.build(load_config(overrides=MICRO + ["model.image_size=64"]), corpus=["go"])
    with pytest.raises(ValueError, match=r"vision_pretrain.json: encoders pretrained at image_size 32, model.image_size is 64"):
        load_pretrained_encoders(other, tmp_path / "v")
    with pytest.raises(ValueError, match="trains tiny_cnn encoders"):
        pretrain_vision(load_config(overrides=MICRO + ["model.rgb_encoder=siglip"]), trajs, tmp_path / "x", VisionPretrainConfig(steps=1))


def test_sft_stage_one_starts_from_the_pretrained_encoders(smoke, tmp_path):
    from safetensors.torch import load_file

    from mobilevla.model.policy import MobileVLAPolicy
    from mobilevla.train.sft import train_sft

    out, trajs = smoke
    cfg = load_config(overrides=MICRO)
    pretrain_vision(cfg, trajs, tmp_path / "vis", VisionPretrainConfig(steps=3, batch_size=8, progress=False))
    # lr 0: the stage does not move the weights, so the checkpoint holds exactly what it started from
    cfg1 = load_config(overrides=MICRO + ["model.max_seq_len=512", "model.vocab_size=1024", "sft.max_steps=1", "sft.lr=0", "sft.batch_size=2",
                                          f"sft.encoder_init={tmp_path / 'vis'}"])
    r = train_sft(cfg1, [out / "mobilevla_cot.jsonl"], tmp_path / "sft1", stage="long")
    pol = MobileVLAPolicy.from_pretrained(r.final)
    sd = load_file(str(tmp_path / "vis" / ENCODERS_FILE))
    for mod in ("rgb", "depth"):
        for k, v in pol.encoders[mod].state_dict().items():
            assert torch.equal(v, sd[f"{mod}.{k}"]), (mod, k)
    # the provenance is saved with the checkpoint (its config.yaml records the run's whole config)
    assert yaml.safe_load((r.final / "config.yaml").read_text())["sft"]["encoder_init"] == str(tmp_path / "vis")


def test_train_vision_cli(smoke, tmp_path):
    out, _ = smoke
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "train", "vision", "--trajectories", str(out / "trajectories"),
                        "--out", str(tmp_path / "v"), "--steps", "3", "--batch-size", "4", "--no-progress",
                        "--set", "model.image_size=32"], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["frames"]["train"] > 0 and (tmp_path / "v" / ENCODERS_FILE).is_file()
    bad = subprocess.run([sys.executable, "-m", "mobilevla.cli", "train", "vision", "--trajectories", str(tmp_path / "nowhere"),
                          "--out", str(tmp_path / "w")], capture_output=True, text=True, timeout=120)
    assert bad.returncode != 0 and "nowhere" in bad.stderr and "not a trajectory folder" in bad.stderr
