"""Does a checkpoint's reasoning see the goal? Teacher-forced check on step records.

    python tools/goal_claims.py CKPT DATA.jsonl [--n 256] [--shuffle-observations]

Greedy reasoning for ``n`` step records of a MobileVLA-CoT file (a fixed random sample), from the
record's own prompt and observation. The goal claim of the template rationale ("The goal is in
view: the green stool, 1.1 m straight ahead" / "The goal is not in view yet"; template-v2's "I see
the goal, the green stool, 1.1 m ..." is read too) is read from the
label and from the model's text, as one of none / near (< 2 m) / far, and the two are
cross-tabulated; so are the stops ("I have reached the goal, so I stop" or the stop answer).
``--shuffle-observations`` gives every record the observation of another record in its batch: a
model whose claims come from what it sees loses accuracy, one that guesses from the text does not.
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import re
import sys
from pathlib import Path

from demo_logs import GOAL_IN_VIEW

CLAIM = re.compile(GOAL_IN_VIEW + r" ([a-z_ ]+?), (?:is )?([0-9.]+) m")


def claim(text: str) -> tuple[str, float | None]:
    m = CLAIM.search(text)
    if not m:
        return "none", None
    d = float(m.group(2))
    return ("near" if d < 2.0 else "far"), d


def is_stop(text: str) -> bool:
    return '"behavior":"stop"' in text.replace(" ", "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("data")
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shuffle-observations", action="store_true")
    ap.add_argument("--max-new-tokens", type=int, default=160)
    a = ap.parse_args(argv)

    import torch

    from mobilevla.model.policy import MobileVLAPolicy
    from mobilevla.schema import CoTRecord

    data = Path(a.data)
    pol = MobileVLAPolicy.from_pretrained(a.checkpoint).eval()
    recs = [json.loads(line) for line in data.open(encoding="utf-8")]
    recs = [r for r in recs if r["granularity"] == "step"]
    random.Random(a.seed).shuffle(recs)
    recs = recs[: a.n]
    conf: collections.Counter = collections.Counter()
    stops: collections.Counter = collections.Counter()
    errs: list[float] = []
    pr = pol.processor
    for i in range(0, len(recs), 32):
        chunk = recs[i: i + 32]
        batch = pr.collate([pr.encode_record(CoTRecord.from_dict(r), root=data.parent, with_target=False) for r in chunk],
                           padding_side="left")
        if a.shuffle_observations:
            for k in ("rgb", "depth", "points"):
                if k in batch:
                    batch[k] = batch[k].roll(1, 0)
        with torch.inference_mode():
            g = pol.generate(batch, max_new_tokens=a.max_new_tokens)
        for r, text in zip(chunk, g.texts):
            (lc, ld), (pc, pd) = claim(r["output"]), claim(text)
            conf[(lc, pc)] += 1
            if ld is not None and pd is not None:
                errs.append(abs(ld - pd))
            stops[(is_stop(r["output"]), is_stop(text))] += 1
    total = sum(conf.values())
    acc = sum(v for (x, y), v in conf.items() if x == y) / max(1, total)
    errs.sort()
    out = {
        "records": total, "shuffled": a.shuffle_observations, "claim_accuracy": round(acc, 3),
        "claims_label_x_model": {f"{x}->{y}": v for (x, y), v in sorted(conf.items())},
        "distance_error_median_m": round(errs[len(errs) // 2], 2) if errs else None, "distance_pairs": len(errs),
        "stops_label_x_model": {f"{x}->{y}": v for (x, y), v in sorted(stops.items())},
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
