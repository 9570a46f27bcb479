"""The ablation harness: every paper ablation has a configuration; helpers on hand-made data."""

from __future__ import annotations

import json

from mobilevla.experiments.ablations import ABLATIONS, measured_columns, main

PAPER_TABLES = {"tab:decoder_ablation", "tab:component_ablation", "tab:cot_necessity", "tab:ablation_rewards", "tab:decoder_design",
                "tab:wm_sweep", "tab:teacher_ablation", "tab:optimization_objective + tab:grpo_vs_ppo", "tab:modal_increment"}


def test_every_paper_ablation_has_a_configuration():
    assert {a.table for a in ABLATIONS.values()} == PAPER_TABLES
    for a in ABLATIONS.values():
        assert a.rows, a.name
        for r in a.rows:
            assert set(r.paper) == set(a.cols), (a.name, r.settings)  # the paper's numbers beside ours
            assert set(r.settings) == set(a.head)
            assert r.interface in ("decoder", "parsing")
            assert r.runnable or r.note


def test_row_counts_match_the_paper():
    n = {a.name: len(a.rows) for a in ABLATIONS.values()}
    assert n == {"decoder_conditioning": 4, "decoder_grpo": 4, "granularity": 5, "rewards": 8, "decoder_arch": 4,
                 "lambda_mov": 5, "rationale_source": 4, "objective": 4, "modalities": 3}


def test_variants_are_valid_configs():
    from mobilevla.experiments.presets import PRESETS
    from mobilevla.experiments.variants import build_config
    from mobilevla.experiments.ablations import _row_variant

    for a in ABLATIONS.values():
        for k, r in enumerate(a.rows):
            v = _row_variant(a, k, r)
            cfg, _ = build_config(PRESETS["smoke"], v)  # strict overrides: a typo raises
            assert cfg.grpo.objective in ("grpo", "ppo", "reward_sft")


def test_phase_repeat_reaches_sft_and_keys_the_stages_only_when_set():
    from dataclasses import replace

    from mobilevla.experiments.presets import PRESETS
    from mobilevla.experiments.variants import Variant, build_config

    v = Variant("plain")
    plain_cfg, plain = build_config(PRESETS["smoke"], v)
    cfg, ov = build_config(replace(PRESETS["smoke"], phase_repeat=4), v)
    assert plain_cfg.sft.phase_repeat == 1 and not any(o.startswith("sft.phase_repeat") for o in plain)
    assert cfg.sft.phase_repeat == 4 and "sft.phase_repeat=4" in ov


def test_measured_columns_from_runs():
    runs = {"model-parsing-r2r-f0": {"SR": 0.25, "SPL": 0.2}, "model-parsing-r2r-f1": {"SR": 0.5, "SPL": 0.4},
            "model-decoder-r2r-f0": {"SR": 1.0, "SPL": 1.0}}
    m = measured_columns(runs, "parsing", {"mean": {"adv_contrib_mov": 0.3, "adv_contrib_beh": 0.5, "adv_contrib_fmt": 0.2}})
    assert m["R2R SR"] == [0.25, 0.5] and m["R2R SPL"] == [0.2, 0.4] and "RxR SR" not in m
    assert m["Adv R_mov %"] == [0.3]


def test_cli_lists_and_rejects_unknown(capsys):
    assert main(["--list"]) == 0
    assert "lambda_mov" in capsys.readouterr().out
    assert main(["lamda_mov"]) == 2
    assert "did you mean 'lambda_mov'" in capsys.readouterr().err


def test_mobilevla_eval_ablation_is_the_harness(capsys):
    from mobilevla import cli

    assert cli.main(["eval", "ablation", "--list"]) == 0  # mounted under eval by the top-level CLI
    assert "tab:wm_sweep" in capsys.readouterr().out
    assert cli.main(["eval", "ablation", "lamda_mov", "--preset", "medium"]) == 2
    assert "did you mean 'lambda_mov'" in capsys.readouterr().err


def test_ablation_rows_run_the_registered_experiments_on_val_unseen():
    from mobilevla.experiments.ablations import ablation_presets
    from mobilevla.experiments.presets import PRESETS

    abl = ablation_presets()
    assert set(abl) == set(PRESETS) >= {"smoke", "medium", "quick", "study"}
    m = abl["medium"]
    assert (m.vln_train, m.sft_action_steps, m.eval_split, m.interfaces) == ({"r2r": 48}, 800, "val_unseen", ("decoder", "parsing"))
    assert PRESETS["quick"].eval_split == "test"  # the registry itself is untouched


def test_rewrite_rationale_keeps_actions(tmp_path):
    from mobilevla.experiments.variants import NO_COT, rewrite_rationale

    recs = [
        {"id": "a", "split": "train", "granularity": "step", "instruction": "go", "output": "<think>see sofa</think><answer>{\"velocity\":[0.2,0.0,0.0],\"behavior\":\"locomotion\"}</answer>",
         "observation": {"rgb": {"paths": ["x.png"]}, "depth": {"paths": ["d.npy"]}}, "action": {"velocity": [0.2, 0.0, 0.0], "behavior": "locomotion"}},
        {"id": "b", "split": "train", "granularity": "nav", "instruction": "go", "output": "<think>turn</think><answer>turn left 15 degrees</answer>",
         "observation": {"rgb": {"paths": ["x.png"]}}},
    ]
    src = tmp_path / "in.jsonl"
    src.write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    info = rewrite_rationale(src, tmp_path / "out.jsonl", ("nav",), modalities=("rgb",))
    assert info == {"records": 2, "rationale_replaced": 1}
    out = [json.loads(line) for line in (tmp_path / "out.jsonl").read_text().splitlines()]
    assert out[0]["output"].startswith(f"<think>{NO_COT}</think><answer>") and out[0]["action"] == recs[0]["action"]
    assert out[0]["output"].endswith(recs[0]["output"].split("</think>")[1])
    assert out[1]["output"] == recs[1]["output"]
    assert set(out[0]["observation"]) == {"rgb"}
