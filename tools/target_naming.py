"""Does the policy's reasoning name the instruction's goal? From a demo run's evaluation logs.

    python tools/target_naming.py RUN [RUN ...]

For each R2R-style episode of ``RUN/eval/model-decoder-r2r-f*/episodes.jsonl`` (a ``mobilevla demo``
run, whose evaluation episodes demo_logs.py regenerates to read the instructions) it
compares the target of the first sentence of the reasoning ("My target is the tv ...") with the
object of the instruction's last sentence ("Stop next to the black tv."): at step 0, and over
all steps grouped by step index (0, 1-4, 5 and later). It also counts how many of the goal-in-view
claims ("The goal is in view: the <colour> <category>, ..."; template-v2 "The goal, the <colour>
<category>, ...") name the goal's category.
"""

from __future__ import annotations

import re
import sys

from demo_logs import GOAL_IN_VIEW, goal_category, load_decoder_episodes

TARGET = re.compile(r"(?:target is|heading for|get to|going to) the ([\w ]+?)(?: by way| as|,|$)")
GOAL_CLAIM = re.compile(GOAL_IN_VIEW + r" (\w+) ([\w ]+?),")  # "<colour> <category>,"


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    for run in argv:
        hits = n = claims = good = 0
        groups = {"0": [0, 0], "1-4": [0, 0], "5+": [0, 0]}
        episodes = load_decoder_episodes(run)
        if episodes is None:
            return 2
        for _, r, spec in episodes:
            goal = goal_category(spec.instruction)
            if goal is None or not r["reasoning"]:
                continue
            t = TARGET.search(r["reasoning"][0].split(".")[0])
            n += 1
            hits += bool(t and t.group(1).replace(" ", "_") == goal)
            for k, text in enumerate(r["reasoning"]):
                t = TARGET.search(text.split(".")[0])
                g = groups["0" if k == 0 else "1-4" if k < 5 else "5+"]
                g[0] += bool(t and t.group(1).replace(" ", "_") == goal)
                g[1] += 1
                for c in GOAL_CLAIM.finditer(text):  # "<colour> <category>," of a goal-in-view claim
                    claims += 1
                    good += c.group(2).replace(" ", "_") == goal
        by_step = ", ".join(f"steps {k}: {a}/{b}" for k, (a, b) in groups.items())
        print(f"{run}: step-0 target = the instruction's goal in {hits}/{n} episodes; by step ({by_step}); "
              f"goal-in-view claims naming the goal's category {good}/{claims}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
