"""What the policy faced when it stopped far from the goal: a real goal-category object, or nothing?

    python scripts/far_stops.py runs/exp/eval-val_unseen/sft4000-s0-val_unseen [...] [--near 3.5] [--out FILE.json]

For every episode of an R2R-style evaluation run (a folder with ``episodes.jsonl``) that ended
"stopped 3 m or more from the goal" (``eval.browser.failure_cause``), the last step's reasoning
and the episode's scene (regenerated) are compared:

* ``claims_not_in_view``: the reasoning says the goal is not in view, and the policy stopped anyway;
* ``claims_other_category``: it says the goal is in view but names another category than the
  goal landmark's;
* ``goal_itself_near``: it names the goal's category and the goal landmark lies within ``--near``
  metres of the stop (straight-line; the stop is 3 m or more from the goal along the floor:
  behind a wall, or a detour away);
* ``other_instance_near``: it names the goal's category, the goal landmark is farther, and
  another object of that category lies within ``--near`` metres;
* ``hallucinated``: it names the goal's category and no object of that category lies within
  ``--near`` metres of the stop, in any direction;
* ``unparsed``: no goal claim, or the episode names no goal landmark (a room goal).

Also reported: for the hallucinated stops, the categories of the nearest object to the stop.
The scene and the goal landmark come from the experiment's own episode list
(``tiny_vln_episodes``, the quick preset's suite shape; episode identity is stable, so any count
covering the ids will do).
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import re
import sys
from pathlib import Path

CLAIM = re.compile(r"\bThe goal is in (?:sight|view): the ([a-z]+) ([a-z_ ]+?)[,.]")


def classify(reasoning: str, goal: tuple[str, str] | None, near: list[tuple[str, str]]) -> str:
    """The far stop's class from its last reasoning, the goal landmark's (object id, category)
    and the (object id, category) of the objects within the radius of the stop (module doc)."""
    if goal is None:
        return "unparsed"
    if re.search(r"\bThe goal is not\b", reasoning or ""):
        return "claims_not_in_view"
    m = CLAIM.search(reasoning or "")
    if not m:
        return "unparsed"
    claimed = m.group(2).strip().replace(" ", "_")
    if claimed != goal[1]:
        return "claims_other_category"
    if goal in near:
        return "goal_itself_near"
    return "other_instance_near" if any(c == goal[1] for _, c in near) else "hallucinated"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="evaluation run folders holding episodes.jsonl")
    ap.add_argument("--near", type=float, default=3.5, help="radius around the stop, m")
    ap.add_argument("--out", default=None, help="write the counts as JSON here")
    args = ap.parse_args(argv)

    from mobilevla.demo import PRESETS, tiny_vln_episodes
    from mobilevla.eval.browser import failure_cause
    from mobilevla.io import read_jsonl_values
    from mobilevla.sim.scenes import generate_scene
    from mobilevla.tasks.vln import r2r_to_sim

    p = PRESETS["quick"]
    scenes: dict[str, tuple[object, dict]] = {}  # scene key -> (scene, its objects by id)
    specs: dict[tuple[str, int], dict] = {}  # (split, count) -> episode id -> EpisodeSpec
    result = {}
    for run in args.runs:
        f = Path(run) / "episodes.jsonl"
        if not f.exists():
            raise SystemExit(f"{run}: no episodes.jsonl there (an evaluation run folder is expected)")
        recs = list(read_jsonl_values(f))
        far = [r for r in recs if failure_cause(r) == "stop_far"]
        if not far:
            result[run] = {"stops_far": 0}
            continue
        split = far[0]["split"]
        n = max(int(str(r["episode_id"]).rsplit("-", 1)[1]) for r in recs)
        if (split, n) not in specs:
            specs[(split, n)] = {e.episode_id: e.spec for e in tiny_vln_episodes("r2r", split, n, p)}
        spec_of = specs[(split, n)]
        counts: collections.Counter = collections.Counter()
        nearest: collections.Counter = collections.Counter()
        for r in far:
            if "reasoning" not in r:
                raise SystemExit(f"{f}: episode {r['episode_id']} logs no reasoning (a model run's log is expected)")
            spec = spec_of[str(r["episode_id"])]
            key = json.dumps([spec.scene_seed, spec.scene_options], sort_keys=True)
            if key not in scenes:
                scene = generate_scene(spec.scene_seed, options=spec.scene_options)
                scenes[key] = (scene, {o.object_id: o for o in scene.objects})
            scene, by_id = scenes[key]
            lm = spec.params.get("goal_landmark")
            if lm is not None and lm not in by_id:
                raise SystemExit(f"{f}: episode {r['episode_id']}: goal landmark {lm!r} is not in its scene")
            x, y, _ = r2r_to_sim(r["positions"][-1])
            dist = sorted((math.hypot(o.position[0] - x, o.position[1] - y), o.object_id, o.category) for o in scene.objects)
            near = [(i, c) for d, i, c in dist if d <= args.near]
            goal = (lm, by_id[lm].category) if lm else None
            cls = classify(r["reasoning"][-1] if r.get("reasoning") else "", goal, near)
            counts[cls] += 1
            if cls == "hallucinated" and dist:
                nearest[dist[0][2]] += 1
        result[run] = {"episodes": len(recs), "stops_far": len(far), **dict(counts),
                       "nearest_at_hallucinated": dict(nearest.most_common(8))}
        print(f"{run}: {len(far)} of {len(recs)} episodes stopped 3 m or more from the goal; "
              + ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1])))
        print("  nearest object at a hallucinated stop: " + ", ".join(f"{c} {k}" for c, k in nearest.most_common(8)))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
