"""Baseline policies (oracle, random, forward) on every benchmark suite and split.

    python benchmarks/eval_baselines.py [--out runs/baselines] [--vln-episodes 20] [--quard-episodes 25] [--g1-trials 10]

Writes one run folder per (policy, suite, split) (resumable), prints the markdown table and
records it in benchmarks/RESULTS.md under "eval baselines".
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from mobilevla.eval.runner import RunConfig, run_suite  # noqa: E402


def headline(m: dict) -> str:
    if "QUARD" in m:
        q = m["QUARD"]
        return f"QUARD avg {q['Average']:.2f} (" + ", ".join(f"{k} {v:.2f}" for k, v in q.items() if k not in ("Average", "episodes")) + ")"
    if "G1" in m:
        g = m["G1"]
        parts = []
        for s in ("tabletop", "shelf", "cluttered"):
            if s in g:
                man = "-" if g[s]["Manip"] is None else f"{g[s]['Manip']:.2f}"
                parts.append(f"{s} Nav {g[s]['Nav']:.2f} / Manip {man} / Full {g[s]['Full']:.2f}")
        return f"G1 Full avg {g['Full Avg']:.2f} (" + "; ".join(parts) + ")"
    return f"NE {m['NE']:.2f}, OS {m['OS']:.2f}, SPL {m['SPL']:.2f}, nDTW {m['nDTW']:.2f}"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="runs/baselines")
    ap.add_argument("--vln-episodes", type=int, default=20)
    ap.add_argument("--quard-episodes", type=int, default=25)
    ap.add_argument("--g1-trials", type=int, default=10)
    ap.add_argument("--splits", default="train,val_seen,val_unseen", help="oracle splits")
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args()
    n = {"r2r": args.vln_episodes, "rxr": args.vln_episodes, "quard": args.quard_episodes, "g1": args.g1_trials}
    rows = []
    jobs = [("oracle", s, sp) for s in ("r2r", "rxr", "quard", "g1") for sp in args.splits.split(",")]
    jobs += [(p, s, "val_unseen") for p in ("random", "forward") for s in ("r2r", "rxr", "quard", "g1")]
    for policy, suite, split in jobs:
        t = time.time()
        m = run_suite(RunConfig(policy=policy, suite=suite, split=split, episodes=n[suite], out=f"{args.out}/{policy}-{suite}-{split}"))
        sr = m["QUARD"]["Average"] if "QUARD" in m else m["G1"]["Full Avg"] if "G1" in m else m["SR"]
        rows.append(f"| {policy} | {suite} | {split} | {m['episodes']} | {sr:.3f} | {headline(m)} | {time.time() - t:.0f} s |")
        print(rows[-1], flush=True)
    body = (
        "SR column: VLN SR (STOP required, < 3.0 m); QUARD mean over the six tasks; G1 mean Full success over the three scenarios.\n\n"
        "| policy | suite | split | episodes | SR | details | wall time |\n|---|---|---|---|---|---|---|\n" + "\n".join(rows)
    )
    print(body)
    if not args.no_record:
        from _results import record

        record("eval baselines", "python benchmarks/eval_baselines.py " + " ".join(sys.argv[1:]), body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
