"""Does the policy's reasoning name the instruction's goal? From a demo run's evaluation logs.

    python scripts/target_naming.py RUN [RUN ...]

For each R2R-style episode of ``RUN/eval/model-decoder-r2r-f*/episodes.jsonl`` (a ``mobilevla demo``
run of the quick preset, whose val_unseen episodes it regenerates to read the instructions) it
compares the target of the first sentence written at step 0 ("My target is the tv ...") with the
object of the instruction's last sentence ("Stop next to the black tv."), and counts how many of
the "The goal, the <colour> <category> ..." claims name the goal's category.
"""

from __future__ import annotations

import glob
import json
import re
import sys

from mobilevla import demo

TARGET = re.compile(r"(?:target is|heading for|get to|going to) the ([\w ]+?)(?: by way| as|,|$)")
GOAL = re.compile(r"next to the (\w+) ([\w ]+?)\.")


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    p = demo.PRESETS["quick"]
    for run in argv:
        files = sorted(glob.glob(f"{run}/eval/model-decoder-r2r-f*/episodes.jsonl"))
        if not files:
            print(f"{run}: no eval/model-decoder-r2r-f*/episodes.jsonl", file=sys.stderr)
            return 2
        hits = n = claims = good = 0
        for f in files:
            fold = int(f.split("-f")[-1].split("/")[0])
            inst = {e.spec.episode_id: e.spec.instruction
                    for e in demo.tiny_vln_episodes("r2r", "val_unseen", p.eval_episodes, p, offset=fold * p.eval_episodes)}
            for line in open(f, encoding="utf-8"):
                r = json.loads(line)
                m = GOAL.search(inst.get(r["episode_id"], ""))
                if not m or not r["reasoning"]:
                    continue
                goal = m.group(2).replace(" ", "_")
                t = TARGET.search(r["reasoning"][0].split(".")[0])
                n += 1
                hits += bool(t and t.group(1).replace(" ", "_") == goal)
                for text in r["reasoning"]:
                    for c in re.finditer(r"The goal, the (\w+) (\w+)", text):
                        claims += 1
                        good += c.group(2) == goal
        print(f"{run}: step-0 target = the instruction's goal in {hits}/{n}; "
              f"'The goal, the X' claims naming the goal's category {good}/{claims}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
