"""What is in front of the policy where it stops far from the goal? From a demo run's evaluation logs.

    python scripts/far_stops.py RUN [RUN ...]

For each R2R-style episode of ``RUN/eval/model-decoder-r2r-f*/episodes.jsonl`` (a ``mobilevla demo``
run of the quick preset) that stopped more than 3 m (geodesic) from the goal, it rebuilds the
episode's scene and lists the objects whose centre is within 2.2 m and 35 degrees of the heading
at the stop (simulator ground truth; the pose ``[x, y, yaw]`` of the last step of the episode's
trace, ``traces/<episode_id>.jsonl``, in the simulator's frame). It counts the stops with any object ahead, those with an object
of the goal's category ahead, and those within the first 5 steps.
"""

from __future__ import annotations

import collections
import json
import math
import sys

from demo_logs import goal_category, load_decoder_episodes
from mobilevla.sim.scenes import generate_scene


def _bearing_deg(dx: float, dy: float, yaw: float) -> float:
    return math.degrees((math.atan2(dy, dx) - yaw + math.pi) % (2 * math.pi) - math.pi)


def main(argv: list[str], max_m: float = 2.2, max_deg: float = 35.0) -> int:
    if not argv:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    for run in argv:
        c: collections.Counter[str] = collections.Counter()
        episodes = load_decoder_episodes(run)
        if episodes is None:
            return 2
        for f, r, spec in episodes:
            if r["success"] or not r["stopped"] or r["geodesic_distances"][-1] <= 3.0:
                continue
            scene = generate_scene(spec.scene_seed, spec.split, spec.scene_options)
            trace = f.parent / "traces" / f"{r['episode_id']}.jsonl"
            if not trace.exists():
                print(f"{trace}: missing (the run was evaluated without traces)", file=sys.stderr)
                return 2
            last = [json.loads(t) for t in trace.read_text(encoding="utf-8").splitlines() if t.strip()][-1]
            x, y, yaw = last["pose"][:3]
            goal_cat = goal_category(spec.instruction)
            ahead = [o for o in scene.objects
                     if math.hypot(o.position[0] - x, o.position[1] - y) < max_m
                     and abs(_bearing_deg(o.position[0] - x, o.position[1] - y, yaw)) < max_deg]
            c["stops > 3 m from the goal"] += 1
            c["with an object ahead"] += bool(ahead)
            c["with one of the goal's category ahead"] += any(o.category == goal_cat for o in ahead)
            c["within the first 5 steps"] += len(r["actions"]) <= 5
        print(f"{run}: " + ", ".join(f"{k} {v}" for k, v in c.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
