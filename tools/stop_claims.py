"""What does the policy claim when it stops? The goal claim of the last reasoning, against the goal.

    python tools/stop_claims.py EVAL_DIR [EVAL_DIR ...]

``EVAL_DIR`` is a ``mobilevla eval run`` output folder of an R2R-style suite (``config.json`` and
``episodes.jsonl``, e.g. the ones ``scripts/seed_study.py`` writes). For every episode that ended
with a stop, the last reasoning's goal-in-view claim ("The goal is in sight: the black chair, 1.8 m
straight ahead") is compared with the instruction's goal ("Stop next to the beige chair."): colour
and category right, category only, colour only, neither, or no claim. Counted separately for
successes (stopped within 3 m) and failures. The episodes are regenerated from the split and the
count (their identity does not depend on the count), in the experiments' suite shape.
"""

from __future__ import annotations

import collections
import json
import re
import sys
from pathlib import Path

from demo_logs import GOAL, GOAL_IN_VIEW

from mobilevla.experiments.episodes import tiny_vln_episodes
from mobilevla.experiments.presets import PRESETS

CLAIM = re.compile(GOAL_IN_VIEW + r" (\w+) ([a-z_ ]+?), (?:is )?[0-9.]+ m")
KINDS = ("colour+category", "category", "colour", "neither", "no claim")


def kind_of(reasoning: str, goal_colour: str, goal_category: str) -> str:
    m = CLAIM.search(reasoning)
    if not m:
        return "no claim"
    colour, category = m.group(1), m.group(2).replace("_", " ").strip()
    if category == goal_category:
        return "colour+category" if colour == goal_colour else "category"
    return "colour" if colour == goal_colour else "neither"


def count(eval_dir: Path) -> dict[str, collections.Counter]:
    cfg = json.loads((eval_dir / "config.json").read_text(encoding="utf-8"))
    episodes = [json.loads(line) for line in (eval_dir / "episodes.jsonl").open(encoding="utf-8") if line.strip()]
    specs = {e.spec.episode_id: e.spec for e in tiny_vln_episodes(cfg.get("suite", "r2r"), cfg["split"], len(episodes), PRESETS["study"])}
    out = {"success": collections.Counter(), "failure": collections.Counter()}
    for e in episodes:
        if not e["stopped"]:
            continue
        spec = specs.get(e["episode_id"])
        m = GOAL.search(spec.instruction) if spec else None
        if m is None or not e.get("reasoning"):
            continue
        row = "success" if e["geodesic_distances"][-1] <= 3.0 else "failure"
        out[row][kind_of(e["reasoning"][-1], m.group(1), m.group(2).strip())] += 1
    return out


def main(argv: list[str]) -> int:
    if argv in (["-h"], ["--help"]):
        print(__doc__.strip(), file=sys.stderr)
        return 0
    if not argv or any(a.startswith("-") for a in argv):  # no folder, or an option it does not have
        print(__doc__.strip(), file=sys.stderr)
        return 2
    for d in argv:
        for name in ("config.json", "episodes.jsonl"):
            if not (Path(d) / name).is_file():
                print(f"{d}: no {name}; EVAL_DIR is a `mobilevla eval run` output folder", file=sys.stderr)
                return 2
    print("| run | stops | " + " | ".join(KINDS) + " |")
    print("|---|---|" + "---|" * len(KINDS))
    for d in argv:
        for row, c in count(Path(d)).items():
            print(f"| {Path(d).name} {row} | {sum(c.values())} | " + " | ".join(str(c[k]) for k in KINDS) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
