"""Experiments: the whole pipeline run end to end, at the top of the package's layers.

* ``presets``: the one registry of experiments (``ExperimentConfig``, ``PRESETS``);
* ``episodes``: an experiment's tiny VLN episodes and the expert's recordings of them;
* ``variants``: what an ablation row changes, and the whole-system config of each stage;
* ``stages``: resumable stage folders keyed by their inputs;
* ``pipeline``: episodes -> data -> vision -> SFT -> DAgger -> GRPO -> evaluation -> report;
* ``demo``: ``mobilevla demo``;
* ``ablations``: the paper's ablation tables, one pipeline variant per row
  (``mobilevla eval ablation``).

Importing this package imports only the standard library.
"""
