"""Where a policy loses the route: its first action where the instruction names it, and its far stops.

    python scripts/first_turns.py runs/exp/eval-val_unseen/oracle-val_unseen runs/exp/eval-val_unseen/qpart-s0-val_unseen ...

The first folder is the oracle's evaluation run (its first action is the expert's), the others
are policies' runs on the same episodes (``episodes.jsonl`` of ``mobilevla eval run`` or
``scripts/seed_study.py``). Printed per policy run:

* of the episodes whose oracle turns at the first step (|omega| > 0.3) to the side the
  instruction's first sentence names ("Turn left at the black counter."), how many the policy's
  first action turns the same way (chance is half);
* its stops 3 m or more from the goal: how many, their median progress along the geodesic to
  the goal (1 - final / initial distance) and their median step count.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from mobilevla.io import iter_jsonl


def load(run: Path) -> dict[str, dict]:
    f = run / "episodes.jsonl"
    if not f.exists():
        raise SystemExit(f"{f}: no such file (expected an evaluation run folder)")
    out = {}
    try:
        for where, r in iter_jsonl(f):
            if not isinstance(r, dict) or "episode_id" not in r:
                raise ValueError(f"{where}: not an episode record (no episode_id)")
            out[str(r["episode_id"])] = r
    except ValueError as e:
        raise SystemExit(str(e)) from None
    return out


def named_first_turns(oracle: dict[str, dict]) -> list[str]:
    """Episodes whose oracle turns at once to the side the instruction's first sentence names."""
    ids = []
    for k, r in oracle.items():
        first = str(r.get("instruction", "")).split(".")[0].lower()
        side = "left" if "left" in first else "right" if "right" in first else None
        w = r["actions"][0]["velocity"][2] if r.get("actions") else 0.0
        if side and abs(w) >= 0.3 and (w > 0) == (side == "left"):
            ids.append(k)
    return ids


def summary(oracle: dict[str, dict], run: dict[str, dict]) -> dict[str, float]:
    named = [k for k in named_first_turns(oracle) if k in run and run[k].get("actions")]
    agree = sum((run[k]["actions"][0]["velocity"][2] > 0) == (oracle[k]["actions"][0]["velocity"][2] > 0) for k in named)
    far = [r for r in run.values() if r.get("stopped") and not r.get("success")]
    prog = [1 - r["geodesic_distances"][-1] / r["geodesic_distances"][0] for r in far if r["geodesic_distances"][0] > 0]
    return {"named": len(named), "same_side": agree, "far_stops": len(far),
            "far_progress": statistics.median(prog) if prog else float("nan"),
            "far_steps": statistics.median([r["steps"] for r in far]) if far else float("nan"),
            "success": sum(bool(r.get("success")) for r in run.values()), "episodes": len(run)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("oracle", type=Path)
    ap.add_argument("runs", type=Path, nargs="+")
    args = ap.parse_args(argv)
    oracle = load(args.oracle)
    for run in args.runs:
        s = summary(oracle, load(run))
        print(f"{run.name}: first action turns the named side {s['same_side']}/{s['named']}; far stops {s['far_stops']}, "
              f"median progress {s['far_progress']:.2f}, median steps {s['far_steps']:g}; SR {s['success']}/{s['episodes']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
