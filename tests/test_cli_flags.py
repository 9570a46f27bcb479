"""One meaning per flag: ``--preset`` names a config preset, ``--experiment`` an experiment,
``--set KEY=VALUE`` an override, on every command; the former names still parse."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from mobilevla.cli import build_parser


def _parse(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(list(argv))


def _options(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """``(command path, action)`` for every option of every (sub)command."""
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from _options(sub, path + (name,))
        elif a.option_strings:
            yield path, a


def test_every_preset_flag_names_a_config_preset_and_every_set_flag_is_an_override():
    from mobilevla.config import PRESETS

    seen_preset = seen_set = 0
    for path, a in _options(build_parser()):
        if a.help == argparse.SUPPRESS:
            continue  # a former flag name, kept working (tested below)
        if "--preset" in a.option_strings:
            seen_preset += 1
            assert a.default in PRESETS.names() and a.choices is None, path
        if "--set" in a.option_strings:
            seen_set += 1
            assert isinstance(a, argparse._AppendAction) and a.metavar == "KEY=VALUE", path
        assert "--override" not in a.option_strings, path
    assert seen_preset >= 4 and seen_set >= 5  # config show, train vision/sft/grpo; + demo


def test_demo_takes_an_experiment_and_set_fields():
    a = _parse("demo")
    assert (a.experiment, a.set, a.out) == ("quick", [], None)  # the README's first command
    a = _parse("demo", "--experiment", "smoke", "--set", "dagger_rounds=2", "--set", "eval_split=val_unseen")
    assert a.experiment == "smoke" and a.set == ["dagger_rounds=2", "eval_split=val_unseen"]
    with pytest.raises(SystemExit):
        _parse("demo", "--experiment", "tiny")  # a config preset is not an experiment


def test_former_flag_names_still_work_and_name_the_new_one(capsys):
    a = _parse("demo", "--preset", "study", "--override", "dagger_steps=3", "--set", "seed=1")
    assert a.experiment == "study" and a.set == ["dagger_steps=3", "seed=1"]
    err = capsys.readouterr().err
    assert "--preset is the former name of --experiment" in err and "--override is the former name of --set" in err
    assert _parse("eval", "ablation", "granularity", "--preset", "medium").experiment == "medium"
    assert _parse("data", "generate", "--preset", "smoke", "--out", "x").record == "smoke"


def test_ablation_and_data_generate_flags():
    a = _parse("eval", "ablation", "granularity", "--experiment", "medium")
    assert (a.name, a.experiment, a.out) == ("granularity", "medium", "runs/ablations")
    assert _parse("eval", "ablation", "--list").experiment == "smoke"
    assert _parse("data", "generate", "--record", "quick", "--out", "x").record == "quick"
    with pytest.raises(SystemExit):
        _parse("data", "generate", "--record", "quick", "--trajectories", "t", "--out", "x")  # one source


def test_config_show_takes_set_and_positional_overrides():
    from mobilevla.config_cli import resolve

    a = _parse("config", "show", "--preset", "small", "--set", "sft.lr=3e-4", "model.max_new_tokens=7")
    cfg = resolve(a)
    assert cfg.preset == "small" and cfg.model.hidden_size == 256
    assert cfg.sft.lr == 3e-4 and cfg.model.max_new_tokens == 7
    # --set applies after the positional overrides
    assert resolve(_parse("config", "show", "sft.lr=1e-3", "--set", "sft.lr=2e-3")).sft.lr == 2e-3


def test_a_demo_set_of_an_unknown_field_names_the_closest():
    from mobilevla.experiments.presets import PRESETS, override_experiment

    with pytest.raises(SystemExit, match="unknown experiment field 'dagger_step'; did you mean 'dagger_steps'"):
        override_experiment(PRESETS["quick"], ["dagger_step=3"])


def test_experiment_fields_choose_the_rationale_variant_and_the_teacher_layout():
    from mobilevla.experiments.pipeline import Pipeline
    from mobilevla.experiments.presets import PRESETS, override_experiment

    p = override_experiment(PRESETS["study"], ["cot_granularities=[]", "goal_check=true"])
    pipe = Pipeline(p, Path("/nonexistent"))
    assert pipe.v.rationale == () and p.goal_check is True
    cfg = pipe._data_config(mix={"step": 1.0}, seed=3)
    assert cfg.teacher.goal_check is True and cfg.seed == 3
    assert Pipeline(PRESETS["study"], Path("/nonexistent")).v.rationale is None
    p = override_experiment(PRESETS["study"], ["goal_claim_range_m=3"])
    assert Pipeline(p, Path("/x"))._data_config(mix={"step": 1.0}, seed=0).teacher.goal_claim_range_m == 3
    assert Pipeline(PRESETS["study"], Path("/x"))._data_config(mix={"step": 1.0}, seed=0).teacher.goal_claim_range_m is None
    with pytest.raises(SystemExit, match="goal_claim_range_m must be a distance > 0"):
        override_experiment(PRESETS["study"], ["goal_claim_range_m=0"])
    assert Pipeline(override_experiment(PRESETS["study"], ['cot_granularities=["episode"]']), Path("/x")).v.rationale == ("episode",)
