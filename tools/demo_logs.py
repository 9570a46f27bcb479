"""Shared by the diagnosis tools: the learned decoder's R2R-style episodes of a demo run.

``decoder_episodes(run)`` yields ``(log_file, record, spec)`` for every line of
``RUN/eval/model-decoder-r2r-f*/episodes.jsonl`` of a ``mobilevla demo`` run, with the episode's
``EpisodeSpec`` regenerated from the run's experiment (``RUN/demo_config.json``: its evaluation
split, episode count and suite shape; the quick experiment on val_unseen for a run folder
without one) and the fold (evaluation seed) in the file name. It raises ``FileNotFoundError``
naming the pattern when the run has no such logs; ``load_decoder_episodes(run)`` prints that
error and returns None instead. ``goal_category`` is the object category of an instruction's
"Stop next to the <colour> <category>." sentence; ``GOAL_IN_VIEW`` opens a goal-in-view claim of
the template rationale, in either version.
"""

from __future__ import annotations

import glob
import json
import re
import sys
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, Iterator

from mobilevla.experiments.episodes import tiny_vln_episodes
from mobilevla.experiments.presets import PRESETS, ExperimentConfig

GOAL = re.compile(r"next to the (\w+) ([\w ]+?)\.")
# template-v2 "The goal, the white box, is 1.1 m ..." / "I see the goal, the white box, 1.1 m ...";
# template-v3 "The goal is in view: the white box, 1.1 m ..." / "The goal is in sight: the ..."
GOAL_IN_VIEW = r"goal(?:, the| is in (?:view|sight): the)"


def goal_category(instruction: str) -> str | None:
    """"... Stop next to the black coffee table." -> "coffee_table"; None without such a sentence."""
    m = GOAL.search(instruction)
    return m.group(2).replace(" ", "_") if m else None


def run_experiment(run: str) -> ExperimentConfig:
    """The experiment a demo run was made with (``RUN/demo_config.json``); without that file, the
    quick experiment evaluated on val_unseen."""
    f = Path(run) / "demo_config.json"
    if not f.exists():
        return replace(PRESETS["quick"], eval_split="val_unseen")
    saved = json.loads(f.read_text(encoding="utf-8"))["preset"]
    known = {k.name for k in fields(ExperimentConfig)}
    return ExperimentConfig(**{k: v for k, v in saved.items() if k in known})


def decoder_episodes(run: str) -> Iterator[tuple[Path, dict[str, Any], Any]]:
    files = sorted(glob.glob(f"{run}/eval/model-decoder-r2r-f*/episodes.jsonl"))
    if not files:
        raise FileNotFoundError(f"{run}: no eval/model-decoder-r2r-f*/episodes.jsonl")
    p = run_experiment(run)
    for f in files:
        fold = int(f.split("-f")[-1].split("/")[0])
        specs = {e.spec.episode_id: e.spec
                 for e in tiny_vln_episodes("r2r", p.eval_split, p.eval_episodes, p, offset=fold * p.eval_episodes)}
        for line in open(f, encoding="utf-8"):
            if line.strip():
                r = json.loads(line)
                if r["episode_id"] in specs:
                    yield Path(f), r, specs[r["episode_id"]]


def load_decoder_episodes(run: str) -> list[tuple[Path, dict[str, Any], Any]] | None:
    try:
        return list(decoder_episodes(run))
    except FileNotFoundError as e:
        print(e, file=sys.stderr)
        return None
