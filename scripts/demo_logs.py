"""Shared by the diagnosis scripts: the learned decoder's R2R-style episodes of a demo run.

``decoder_episodes(run)`` yields ``(log_file, record, spec)`` for every line of
``RUN/eval/model-decoder-r2r-f*/episodes.jsonl`` of a ``mobilevla demo`` run of the quick preset,
with the episode's ``EpisodeSpec`` regenerated from the fold (evaluation seed) in the file name.
It raises ``FileNotFoundError`` naming the pattern when the run has no such logs.
"""

from __future__ import annotations

import glob
import json
from pathlib import Path
from typing import Any, Iterator

from mobilevla import demo

GOAL_PATTERN = r"next to the (\w+) ([\w ]+?)\."


def decoder_episodes(run: str) -> Iterator[tuple[Path, dict[str, Any], Any]]:
    files = sorted(glob.glob(f"{run}/eval/model-decoder-r2r-f*/episodes.jsonl"))
    if not files:
        raise FileNotFoundError(f"{run}: no eval/model-decoder-r2r-f*/episodes.jsonl")
    p = demo.PRESETS["quick"]
    for f in files:
        fold = int(f.split("-f")[-1].split("/")[0])
        specs = {e.spec.episode_id: e.spec for e in demo.tiny_vln_episodes("r2r", "val_unseen", p.eval_episodes, p, offset=fold * p.eval_episodes)}
        for line in open(f, encoding="utf-8"):
            if line.strip():
                r = json.loads(line)
                if r["episode_id"] in specs:
                    yield Path(f), r, specs[r["episode_id"]]
