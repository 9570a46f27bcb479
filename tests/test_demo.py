"""`mobilevla demo --experiment smoke` end to end (slow: about 1-2 minutes on 2 shared cores)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
import os
import subprocess
import sys
import time

import pytest


def test_demo_parser_is_light():
    import argparse

    from mobilevla.experiments import demo

    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    demo.add_parser(sub, "demo")
    args = p.parse_args(["demo"])
    assert args.experiment == "quick" and args.out is None  # no flags = the README's main command
    r = subprocess.run([sys.executable, "-c", "import sys, mobilevla.experiments.demo, mobilevla.experiments.ablations, mobilevla.demo; "
                        "print('torch' in sys.modules, 'mujoco' in sys.modules)"],
                       capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "False False"  # heavy imports only inside the handler


@pytest.mark.slow
def test_smoke_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "mobilevla.cli", "demo", "--experiment", "smoke", "--out", str(out), "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    took = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    # progress for each stage, the final tables printed
    for stage in ("episodes", "data engine", "SFT stage 1", "SFT stage 2", "DAgger round 1: policy rollouts",
                  "DAgger round 1: SFT stage 2 on the aggregated data", "GRPO", "closed-loop evaluation", "report"):
        assert stage in r.stderr
    # DAgger: the policy's own rollouts, every state labelled by the expert, became step records
    from mobilevla.trajectory import Trajectory

    rolls = sorted(out.glob("dagger-*/rollouts/trajectories/*/trajectory.json"))
    assert len(rolls) == 2
    t = Trajectory.load(rolls[0].parent)
    assert t.source == "policy-rollout" and t.steps and 0 <= t.extras["rollout"]["expert_steps"] <= len(t.steps)
    assert sum(1 for _ in open(next(out.glob("dagger-*/rollouts/data/mobilevla_cot.jsonl")))) >= 1
    assert "| Method | R2R NE↓" in r.stdout
    md = (out / "report.md").read_text()
    assert "## VLN-CE (tab. vlnce layout)" in md and "Ours, tiny (learned decoder)" in md and "Forward-only" in md
    assert "## Decision latency and failures (tab. real_protocol layout)" in md
    m = json.loads((out / "metrics.json").read_text())
    assert {"preset", "runs", "summary", "claim", "tables", "timings", "data_stats", "training", "figures", "pages"} <= set(m)
    assert {"model-decoder-r2r-f0", "model-parsing-r2r-f0", "random-r2r-f0", "forward-r2r-f0", "oracle-r2r-f0"} <= set(m["runs"])
    assert m["claim"]["measured"] and "p_mcnemar" in m["claim"]["forward"]  # the verdict is a paired test
    assert set(m["runs"]["model-decoder-r2r-f0"]["ci95"]) >= {"SR", "OS", "NE", "SPL", "nDTW"}
    for run in m["runs"].values():
        assert {"NE", "OS", "SR", "SPL", "nDTW", "SDTW", "PL", "episodes"} <= set(run)
    assert m["runs"]["oracle-r2r-f0"]["SR"] == 1.0
    assert m["figures"] and all((out / f).exists() for f in m["figures"])
    assert m["pages"] and all((out / p).exists() for p in m["pages"])
    assert (out / "config.yaml").exists() and (out / "demo_config.json").exists()
    # per-episode logs carry the reasoning of every step, the actions and the timings
    line = json.loads((out / "eval" / "model-decoder-r2r-f0" / "episodes.jsonl").read_text().splitlines()[0])
    assert len(line["reasoning"]) == len(line["actions"]) == len(line["step_ms"]) == line["steps"]
    # resumable: a second run skips every stage, with progress bars or without (--quiet)
    t1 = time.perf_counter()
    r2 = subprocess.run([c for c in cmd if c != "--quiet"], capture_output=True, text=True, env=env, timeout=600)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert r2.stderr.count("skipped") >= 5
    assert time.perf_counter() - t1 < took
    # a dataset written by another version of the template teacher is refused, not reused
    done = out / "data" / "DONE.json"
    info = json.loads(done.read_text())
    assert info["inputs"]["teacher"].startswith("template-v")
    info["inputs"]["teacher"] = "template-v2"
    done.write_text(json.dumps(info))
    r3 = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert r3.returncode != 0 and "made with other settings" in r3.stderr and "template-v2" in r3.stderr


def test_stage_folder_made_with_other_settings_is_refused(tmp_path):
    from mobilevla.experiments.stages import Stages

    calls = []
    st = Stages(tmp_path, 3, progress=False)
    st.run("s", tmp_path / "s", lambda d: calls.append(1) or {"x": 1}, ["a=1", "grpo.b=2"])
    st.run("s", tmp_path / "s", lambda d: calls.append(1) or {"x": 1}, ["a=1", "grpo.b=2"])
    assert calls == [1]  # the second run reused the folder
    with pytest.raises(SystemExit, match="made with other settings"):
        st.run("s", tmp_path / "s", lambda d: {}, ["a=2", "grpo.b=2"])
    only_a = lambda ov: [o for o in ov if not o.startswith("grpo.")]  # noqa: E731
    st.run("s", tmp_path / "s", lambda d: calls.append(1) or {}, ["a=1", "grpo.b=3"], relevant=only_a)
    assert calls == [1]  # what the folder does not depend on may differ


def test_override_changes_preset_fields_and_refuses_unknown_ones():
    from mobilevla.experiments.presets import PRESETS, override_experiment

    p = override_experiment(PRESETS["quick"], ["dagger_rounds=2", "dagger_beta=0.25", "eval_split=val_unseen", "interfaces=[\"parsing\"]"])
    assert (p.dagger_rounds, p.dagger_beta, p.eval_split, p.interfaces) == (2, 0.25, "val_unseen", ("parsing",))
    assert PRESETS["quick"].dagger_rounds == 0  # the preset itself is untouched
    with pytest.raises(SystemExit, match="did you mean 'dagger_steps'"):
        override_experiment(PRESETS["quick"], ["dagger_step=3"])
    with pytest.raises(SystemExit, match="unknown experiment field"):
        override_experiment(PRESETS["quick"], ["no-equals-sign"])


def test_study_is_quick_with_longer_sft_and_headlines_come_from_the_test_split():
    from dataclasses import asdict

    from mobilevla.experiments.presets import PRESETS
    from mobilevla.experiments.ablations import ablation_presets

    q, s = asdict(PRESETS["quick"]), asdict(PRESETS["study"])
    # the same recipe: only SFT stage 2's length differs
    assert {k for k in q if q[k] != s[k]} == {"name", "sft_action_steps"}
    assert q["instruction_part"] and s["instruction_part"]
    assert q["vision_pretrain_steps"] == s["vision_pretrain_steps"] == 2400 and s["dagger_rounds"] == 0
    # the ablation tables' size, as they were measured
    assert PRESETS["medium"].vision_pretrain_steps == 800 and not PRESETS["medium"].instruction_part
    assert s["sft_action_steps"] == 3 * q["sft_action_steps"]
    assert PRESETS["quick"].eval_split == "test" and PRESETS["quick"].eval_episodes >= 200
    assert all(p.eval_split == "val_unseen" for p in ablation_presets().values())  # choices on val_unseen


def test_stages_after_a_dagger_round_depend_on_its_settings():
    from dataclasses import replace

    from mobilevla.experiments.pipeline import dagger_round_keys
    from mobilevla.experiments.presets import PRESETS

    p = replace(PRESETS["study"], dagger_rounds=1)
    base = dagger_round_keys("sft2", 1, p)
    assert dagger_round_keys("sft2", 1, replace(p)) == base  # the same settings reuse the folders
    # a round that differs in any DAgger field, or starts from another checkpoint, ends with
    # another checkpoint key, so the GRPO stage after it is not reused from the other run
    for other in (replace(p, dagger_beta=0.0), replace(p, dagger_steps=3000), replace(p, dagger_episodes=100),
                  replace(p, dagger_g1_per_task=2)):
        key, after = dagger_round_keys("sft2", 1, other)
        assert key != base[0] and after != base[1]
    assert dagger_round_keys("other-sft2", 1, p)[1] != base[1]
    assert dagger_round_keys("sft2", 2, p)[1] != base[1]


def test_dagger_on_g1_trials_rolls_out_on_every_scenario_and_task():
    from dataclasses import replace

    from mobilevla.experiments.pipeline import dagger_episodes
    from mobilevla.experiments.presets import PRESETS
    from mobilevla.tasks.manipulation import G1_TASKS

    p = replace(PRESETS["multitask"], dagger_rounds=1, dagger_episodes=0, dagger_g1_per_task=2)
    eps = dagger_episodes(p)
    pairs = {(e.meta["scenario"], e.meta["task"]) for e in eps}
    assert pairs == {(sc, t) for sc, ts in G1_TASKS.items() for t in ts} and len(eps) == 2 * len(pairs)
    assert all(e.suite == "g1" and e.robot == "g1" and e.split == "train" and e.plan for e in eps)
    both = dagger_episodes(replace(p, dagger_episodes=3))
    assert [e.suite for e in both[:3]] == ["r2r"] * 3 and both[3:] == eps
    with pytest.raises(ValueError, match="dagger_episodes or dagger_g1_per_task"):
        replace(p, dagger_g1_per_task=0)
    with pytest.raises(ValueError, match="must be >= 0"):
        replace(p, dagger_g1_per_task=-1)


def test_goal_claim_weight_reaches_both_sft_stages_and_only_them():
    from dataclasses import replace

    from mobilevla.experiments.presets import PRESETS
    from mobilevla.experiments.variants import Variant, build_config, sft_only

    p = PRESETS["study"]
    cfg, ov = build_config(p, Variant("base"))
    assert cfg.sft.goal_claim_weight == 1.0 and not any("goal_claim_weight" in o for o in ov)  # study's keys unchanged
    cfg, ov = build_config(replace(p, goal_claim_weight=10.0), Variant("base"))
    assert cfg.sft.goal_claim_weight == 10.0
    assert "sft.goal_claim_weight=10.0" in sft_only(ov)  # keys the SFT stages, so they are trained anew


def test_experiment_workers_default_to_one_process_per_core_for_the_simulator_only():
    from mobilevla.experiments.presets import PRESETS, ExperimentConfig

    p = PRESETS["quick"]
    assert p.workers is None
    assert p.stage_workers("sim") == max(1, os.cpu_count() or 1) and p.stage_workers("model") == 1
    fixed = replace(p, workers=3)
    assert fixed.stage_workers("sim") == fixed.stage_workers("model") == 3
    with pytest.raises(ValueError, match="stage must be"):
        p.stage_workers("eval")
    with pytest.raises(ValueError, match="experiment field workers"):
        ExperimentConfig(name="bad", workers=0)


def test_the_instruction_part_reaches_the_data_engine_for_every_training_episode():
    from mobilevla.experiments.pipeline import Pipeline
    from mobilevla.experiments.presets import PRESETS
    from mobilevla.tasks.instructions import current_part

    p = replace(PRESETS["quick"], vln_train={"r2r": 5})
    cfg = Pipeline(p, Path("unused"))._data_config(mix=dict(p.mix), seed=0)
    assert cfg.teacher.instruction_part and sorted(cfg.instruction_parts) == [f"r2r-{k}" for k in range(1, 6)]
    for parts in cfg.instruction_parts.values():
        assert parts[-1][0].startswith("Stop") and current_part(parts, 0.0, at_goal=True) == parts[-1][0]
    assert not cfg.history_parts  # the records' history entries carry no sentence with nav_step
    off = Pipeline(replace(p, instruction_part=False), Path("unused"))._data_config(mix=dict(p.mix), seed=0)
    assert not off.teacher.instruction_part and off.instruction_parts == {}
    hist = replace(p, model_overrides=["model.history_format=nav_step_part"])
    assert Pipeline(hist, Path("unused"))._data_config(mix=dict(p.mix), seed=0).history_parts
    assert not cfg.task_parts  # every quick episode has route parts
    # with QUARD or G1 episodes in training their task's sentence stands in for the route's
    mt = replace(PRESETS["multitask"], vln_train={"r2r": 2}, instruction_part=True)
    assert Pipeline(mt, Path("unused"))._data_config(mix=dict(p.mix), seed=0).task_parts
    assert not Pipeline(replace(mt, instruction_part=False), Path("unused"))._data_config(mix=dict(p.mix), seed=0).task_parts
    # G1 phase goals reach the data engine only with G1 trials in training
    assert not Pipeline(mt, Path("unused"))._data_config(mix=dict(p.mix), seed=0).g1_phase_goals
    assert Pipeline(replace(mt, g1_phase_goals=True), Path("unused"))._data_config(mix=dict(p.mix), seed=0).g1_phase_goals
    assert not Pipeline(replace(mt, g1_phase_goals=True, g1_train_per_task=0), Path("unused"))._data_config(mix=dict(p.mix), seed=0).g1_phase_goals
