"""Closed-loop evaluation throughput: decisions per second (model + simulator, 2 cores) of
lockstep evaluation (``eval.model_policy.run_checkpoint``, one batched, batch-invariant model
call per step) beside one episode at a time (``batch=1``), on the same episodes and checkpoint.

    python benchmarks/bench_eval.py --checkpoint runs/demo-quick/grpo-*/final [--episodes N] [--rows refill32,chunks32,plain1]

Rows: lockstep with 32 and 16 slots, each refilled with the next episode as its episode ends
(the runner's default: generation stops at </think>, the decoder reads the reasoning only), the
same writing the answer text too (``answer32``, what the evaluation did before); lockstep in chunks of 32 played to their end one after another (no
refill: a chunk's last calls carry few live episodes); one episode at a time with the
batch-invariant call (16 rows per call, the row's result independent of the batch) and with a
plain one-row call (``invariant_rows = 0``: the baseline, whose actions may differ in the last
float bits).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))


ROWS = {  # name: (label, batch, invariant_rows (None: the default), refill, write_answer (None: the default))
    "refill32": ("lockstep, 32 slots refilled", 32, None, True, None),
    "answer32": ("lockstep, 32 slots refilled, answer text written", 32, None, True, True),
    "refill16": ("lockstep, 16 slots refilled", 16, None, True, None),
    "chunks32": ("lockstep, chunks of 32, no refill", 32, None, False, None),
    "invariant1": ("one episode at a time, batch-invariant call", 1, None, True, None),
    "plain1": ("one episode at a time, plain one-row call", 1, 0, True, None),
}


def run(ckpt: str, eps, batch: int, invariant_rows: int | None, refill: bool, out: Path, write_answer: bool | None = None) -> dict:
    from mobilevla.eval import model_policy
    from mobilevla.model.policy import INVARIANT_ROWS

    pol = model_policy.load_checkpoint_policy(ckpt, "decoder")
    pol.invariant_rows = INVARIANT_ROWS if invariant_rows is None else invariant_rows
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    m = model_policy.run_checkpoint(ckpt, out=out, episodes=eps, batch=batch, trace=False, image_size=64, refill=refill,
                                    write_answer=write_answer)
    wall = time.perf_counter() - t0
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    steps = sum(r["steps"] for r in rows)
    return {"wall": wall, "decisions": steps, "dps": steps / wall, "SR": m["SR"], "actions": {r["episode_id"]: r["actions"] for r in rows}}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated, of {', '.join(ROWS)}; the last is the "
                    "speed baseline, the first the reference for the actions")
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args()
    names = [r.strip() for r in args.rows.split(",") if r.strip()]
    bad = [r for r in names if r not in ROWS]
    if bad or not names:
        ap.error(f"--rows: unknown {bad}; choose from {', '.join(ROWS)}")
    from mobilevla.demo import PRESETS, tiny_vln_episodes

    eps = tiny_vln_episodes("r2r", args.split, args.episodes, PRESETS["quick"])
    tmp = Path(tempfile.mkdtemp(prefix="bench-eval-"))
    res = []
    for key in names:
        name, batch, inv, refill, answer = ROWS[key]
        r = run(args.checkpoint, eps, batch, inv, refill, tmp / key, answer)
        res.append((name, r))
        print(f"{name}: {r['decisions']} decisions in {r['wall']:.1f} s = {r['dps']:.2f}/s", file=sys.stderr, flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    base = res[-1][1]
    ref = res[0][1]["actions"]
    lines = [f"The quick preset's episode shape, {args.episodes} {args.split} episodes (up to 100 steps), 64 px RGB-D, one process, "
             f"checkpoint `{args.checkpoint}`. Decisions/s = policy decisions (model + simulator step + rendering) per wall second.", "",
             f"| setting | decisions | wall (s) | decisions/s | vs {res[-1][0]} | SR | actions identical to {res[0][0]} |",
             "|---|---:|---:|---:|---:|---:|---|"]
    for name, r in res:
        same = sum(r["actions"][e] == ref[e] for e in ref)
        lines.append(f"| {name} | {r['decisions']} | {r['wall']:.1f} | {r['dps']:.2f} | {r['dps'] / base['dps']:.2f}x | {100 * r['SR']:.1f} | "
                     f"{same}/{len(ref)} episodes |")
    body = "\n".join(lines)
    print(body)
    if not args.no_record:
        from _results import record

        record("closed-loop evaluation throughput (bench_eval.py)", f"python benchmarks/bench_eval.py --checkpoint {args.checkpoint} "
               f"--episodes {args.episodes} --rows {','.join(names)}", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
