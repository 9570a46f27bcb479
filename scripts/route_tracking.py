"""Where on the route a policy thinks it is: the instruction sentence its step rationales name
("Now: stop next to the desk.") against the one the route says is being carried out.

    python scripts/route_tracking.py --split val_unseen runs/exp/eval-val_unseen/qpart-s0-val_unseen ...

Each folder is an evaluation run (``episodes.jsonl`` of ``mobilevla eval run`` or
``scripts/seed_study.py``) of a policy trained with the instruction part
(``instruction_part=true``) on the quick preset's R2R-style episodes of ``--split``. The route's
sentence of a step is ``tasks.instructions.current_part`` at the step's geodesic distance to the
goal, as the data engine labels it. Printed per run:

* for each ending (success, far stop, other), how many episodes first name the goal's sentence
  (the stop) more than ``GOAL_PART_M`` (3 m) from the goal, within it, or never;
* the median geodesic distance at which the far stops first name the goal's sentence;
* over every step, how often the named sentence's opening (its verb and side, "turn left",
  "walk forward") is the route's.
"""

from __future__ import annotations

import argparse
import collections
import statistics
import sys
from pathlib import Path

from mobilevla.experiments.episodes import vln_options
from mobilevla.experiments.presets import PRESETS
from mobilevla.history import reasoning_part
from mobilevla.io import iter_jsonl
from mobilevla.tasks.instructions import GOAL_PART_M, current_part
from mobilevla.tasks.vln_suite import generate_vln_suite


def _opening(sentence: str) -> str:
    """A sentence's verb and side ("turn left at the lamp." -> "turn left")."""
    s = sentence.lower()
    for cut in (" at ", " past ", " and ", " into ", " next to ", "."):
        s = s.split(cut)[0]
    return s.strip()


def track(run: Path, parts: dict[str, list]) -> tuple[collections.Counter, list[float], float]:
    f = run / "episodes.jsonl"
    if not f.exists():
        raise SystemExit(f"{f}: no such file (expected an evaluation run folder)")
    endings: collections.Counter = collections.Counter()
    far_first: list[float] = []
    agree = total = 0
    try:
        records = list(iter_jsonl(f))
    except ValueError as e:
        raise SystemExit(str(e)) from None
    for where, r in records:
        if not isinstance(r, dict) or r.get("episode_id") not in parts:
            raise SystemExit(f"{where}: not an episode of the split's first {len(parts)}")
        p = parts[r["episode_id"]]
        named = [reasoning_part(t) or "" for t in r["reasoning"]]
        dist = r["geodesic_distances"]
        for i, s in enumerate(named):
            total += 1
            agree += _opening(s) == _opening(current_part(p, dist[i]))
        first = next((i for i, s in enumerate(named) if s.startswith("stop")), None)
        ending = "success" if r["success"] else ("far stop" if r["stopped"] else "other")
        where = "never" if first is None else (f"> {GOAL_PART_M:g} m" if dist[first] > GOAL_PART_M else f"<= {GOAL_PART_M:g} m")
        endings[(ending, where)] += 1
        if ending == "far stop" and first is not None:
            far_first.append(dist[first])
    return endings, far_first, agree / max(1, total)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("--episodes", type=int, default=200)
    a = ap.parse_args(argv)
    eps, _ = generate_vln_suite("r2r", a.split, a.episodes, vln_options(PRESETS["quick"]))
    parts = {f"r2r-{i + 1}": e.info["instruction_parts"] for i, e in enumerate(eps)}
    for run in a.runs:
        endings, far_first, agree = track(run, parts)
        print(f"{run}:")
        for (ending, where), k in sorted(endings.items()):
            print(f"  {ending:8s} goal's sentence first named {where:8s}: {k}")
        med = f"{statistics.median(far_first):.2f} m" if far_first else "-"
        print(f"  far stops: goal's sentence first named at a median {med} from the goal")
        print(f"  steps whose named sentence opens as the route's: {agree:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
