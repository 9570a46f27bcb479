"""The experiments' former module name: ``mobilevla.experiments`` re-exported for the scripts
that import ``mobilevla.demo`` (the ``mobilevla demo`` command is ``experiments.demo``)."""

from __future__ import annotations

from .experiments.demo import add_parser
from .experiments.episodes import record_trajectories, tiny_vln_episodes, vln_options
from .experiments.pipeline import Pipeline, run_demo
from .experiments.presets import DEMO_MODEL, PRESETS, ExperimentConfig, override_experiment
from .experiments.stages import Stages, key_of
from .experiments.variants import NO_COT, Variant, build_config, rewrite_rationale

DemoPreset = ExperimentConfig
override_preset = override_experiment

__all__ = ["add_parser", "run_demo", "PRESETS", "DemoPreset", "ExperimentConfig", "Pipeline", "Variant", "tiny_vln_episodes",
           "rewrite_rationale", "record_trajectories", "vln_options", "DEMO_MODEL", "NO_COT", "build_config", "Stages",
           "key_of", "override_preset"]
