"""The multitask experiment: one checkpoint trained on R2R, RxR, QUARD and G1 demonstrations
(both embodiments), loaded and run closed-loop on the Go2 and on the G1 in the simulator."""

from __future__ import annotations

import json
import math

import pytest

from mobilevla.experiments.presets import PRESETS


def test_multitask_presets_train_and_score_every_family():
    for name in ("multitask", "multitask-smoke"):
        p = PRESETS[name]
        assert set(p.vln_train) == {"r2r", "rxr"} and p.quard_train_per_task > 0 and p.g1_train_per_task > 0
        assert p.rxr_episodes > 0 and p.quard_per_task > 0 and p.g1_per_task > 0 and p.quard_model and p.g1_model
    p = PRESETS["multitask"]
    assert (p.eval_episodes, p.rxr_episodes, p.quard_per_task, p.g1_per_task) == (200, 200, 25, 10)
    assert p.dagger_rounds == PRESETS["study"].dagger_rounds
    for name in ("smoke", "quick", "study", "medium"):  # the navigation-only experiments stay so
        q = PRESETS[name]
        assert (q.quard_train_per_task, q.g1_train_per_task, q.quard_model, q.g1_model) == (0, 0, False, False)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from mobilevla.experiments.pipeline import Pipeline

    out = tmp_path_factory.mktemp("multitask")
    pipe = Pipeline(PRESETS["multitask-smoke"], out, progress=False)
    ds, ckpt = pipe.train()
    return pipe, ds, ckpt, out


@pytest.mark.slow
def test_the_mixture_holds_both_embodiments_and_every_family(trained):
    pipe, ds, _, _ = trained
    fam = pipe.traj_info["families"]
    assert set(fam) == {"r2r", "rxr", "quard", "g1"}
    assert fam["quard"]["episodes"] == 6 and fam["g1"]["episodes"] == 12
    assert all(f["expert_success"] == f["episodes"] for f in fam.values()), fam
    recs = [json.loads(line) for line in ds.read_text().splitlines()]
    assert {r["provenance"]["suite"] for r in recs} == {"r2r", "rxr", "quard", "g1"}
    assert {r["embodiment"] for r in recs} == {"go2", "g1"}
    stats = json.loads((ds.parent / "stats.json").read_text())
    assert set(stats["families"]) == {"r2r", "rxr", "quard", "g1"}
    # a dataset with G1 trials is kept by its QC version (pipeline.G1_QC_VERSION)
    from mobilevla.experiments.pipeline import G1_QC_VERSION

    assert ds.parent.name.endswith(f"-qc{G1_QC_VERSION}")
    assert json.loads((ds.parent / "DONE.json").read_text())["inputs"]["g1_qc"] == G1_QC_VERSION


@pytest.mark.slow
def test_one_checkpoint_loads_and_acts_on_the_go2_and_the_g1(trained, tmp_path):
    from mobilevla.eval.model_policy import run_checkpoint
    from mobilevla.model import MobileVLAPolicy
    from mobilevla.sim.robots import ROBOTS
    from mobilevla.tasks.suites import build_episodes

    _, _, ckpt, _ = trained
    pol = MobileVLAPolicy.from_pretrained(ckpt)
    names = set(pol.vocab.names)
    assert names >= set(ROBOTS["go2"].skills) | set(ROBOTS["g1"].skills)
    for suite, robot in (("quard", "go2"), ("g1", "g1")):
        eps = build_episodes(suite, "test", 1)[:2]
        assert {e.robot for e in eps} == {robot}
        m = run_checkpoint(ckpt, suite=suite, split="test", out=tmp_path / suite, episodes=eps, max_steps=3, image_size=32,
                           batch=2, save_frames=False)
        assert m["episodes"] == 2 and m["suite"] == suite
        logs = [json.loads(line) for line in (tmp_path / suite / "episodes.jsonl").read_text().splitlines()]
        assert len(logs) == 2
        for log in logs:
            assert 1 <= log["steps"] <= 3 and len(log["actions"]) == log["steps"]
            for a in log["actions"]:
                assert all(math.isfinite(v) for v in a["velocity"]) and a["behavior"] in names
            assert len(log["positions"]) == log["steps"] + 1
