"""Score trained demo runs (one per training seed) on fixed episode sets, with CIs and paired tests.

    python scripts/seed_study.py --runs runs/exp/quick-s0 runs/exp/quick-s1 runs/exp/quick-s2 \
        --split test --episodes 200 --fit 200 --out runs/exp/quick-study

For every run folder (``mobilevla demo --train-only --seed S --out DIR``; its ``CHECKPOINT``
file names the trained checkpoint), the learned-decoder policy plays:

* ``--episodes`` episodes of ``--split`` (the demo's tiny R2R-style suite, episodes 1..N);
* ``--fit`` of its own *training* episodes (train split, episodes 1..N: closed-loop fit).

Forward-only, random and the oracle play the same episodes once, also when several studies (one
process per seed, ``--no-summary``) fill one ``--out`` at once: the first plays them under a lock
file, the others wait; give each of them ``--threads 1`` on a small machine (three processes with
torch's default threads each ran about four times slower on 2 cores). Every evaluation folder is
resumable. ``summary.json`` / ``summary.md`` hold, per seed and split: SR / OS / NE / SPL with
95% intervals, exact McNemar against forward-only, over seeds the mean with a Student-t
interval, and how each row's episodes ended (``failure_table``: the episode browser's failure
causes). Nothing is chosen here: the episode sets are fixed before anything is run.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import sys
from pathlib import Path


def checkpoint_of(run: Path) -> Path:
    f = run / "CHECKPOINT"  # written by mobilevla demo --train-only
    if f.exists():
        return Path(f.read_text().strip())
    cands = sorted(run.glob("grpo-*/final")) or sorted(run.glob("sft-action-*/final"))
    if not cands:
        raise SystemExit(f"{run}: no finished checkpoint (grpo-*/final or sft-action-*/final)")
    return cands[-1]


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="*", default=[])
    ap.add_argument("--baseline-runs", nargs="*", default=[],
                    help="one run folder per --runs entry (same seed, other recipe), or its outcomes file on the split "
                         "(mobilevla eval outcomes): paired per seed and pooled over seeds")
    ap.add_argument("--no-summary", action="store_true", help="play and log only (several studies filling one --out at once)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--fit", type=int, default=200, help="training episodes replayed closed-loop (0: none)")
    ap.add_argument("--preset", default="quick", help="the demo preset whose episode shape is used")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--out", required=True)
    ap.add_argument("--goal-claim-min-prob", type=float, default=None,
                    help="the goal claim's confidence floor for every run (generation.GoalClaimRule); default: each checkpoint's")
    ap.add_argument("--stop-confirmations", type=int, default=None,
                    help="stops obeyed only when confirmed after this many forward steps, for every run "
                         "(history.StopConfirmation); default: each checkpoint's")
    ap.add_argument("--turn-commitment", action=argparse.BooleanOptionalAction, default=None,
                    help="turns on the spot keep their direction, for every run (history.TurnCommitment); "
                         "default: each checkpoint's")
    ap.add_argument("--threads", type=int, default=0,
                    help="torch threads per checkpoint play, also OMP/OpenBLAS/MKL threads unless set (0: the "
                         "libraries' defaults, all cores); one process per seed on a small machine wants 1, or the "
                         "processes oversubscribe its cores")
    ap.add_argument("--action-interface", choices=("decoder", "parsing"), default="decoder",
                    help="the learned action decoder, or deterministic parsing of the answer text (the paper's baseline)")
    ap.add_argument("--tag", default="", help="suffix of the run rows, <run><tag>-<split>; write a leading dash as --tag=-claim70")
    args = ap.parse_args(argv)
    if args.baseline_runs and len(args.baseline_runs) != len(args.runs):
        ap.error(f"--baseline-runs needs one folder per --runs entry ({len(args.runs)}), got {len(args.baseline_runs)}")
    if args.threads > 0:
        # before numpy and torch load: without it each process kept a second busy thread, and
        # six processes on 2 cores played 25-50 times slower
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, str(args.threads))

    from mobilevla.demo import PRESETS, tiny_vln_episodes
    from mobilevla.eval.metrics import vln_rows_of_run
    from mobilevla.eval.model_policy import run_checkpoint
    from mobilevla.eval.runner import RunConfig, run_suite
    from mobilevla.eval.stats import compare_rows, metric_intervals, seed_ci

    p = PRESETS[args.preset]
    out = Path(args.out)
    sets = {args.split: tiny_vln_episodes("r2r", args.split, args.episodes, p)}
    if args.fit:
        sets["train"] = tiny_vln_episodes("r2r", "train", args.fit, p)

    log_rows = vln_rows_of_run

    summary: dict = {"split": args.split, "episodes": args.episodes, "fit": args.fit, "preset": args.preset, "runs": {}}
    out.mkdir(parents=True, exist_ok=True)
    # several studies may fill one --out at once (one process per seed): the first to take the
    # lock plays the baselines, the others wait for it and then find them played
    with open(out / ".baselines.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        for split, eps in sets.items():
            for b in ("forward", "random", "oracle"):
                d = out / f"{b}-{split}"
                if (d / "metrics.json").exists() and args.runs:
                    continue  # played before (baselines are the same for every run)
                print(f"[study] {b} on {len(eps)} {split} episodes", file=sys.stderr, flush=True)
                run_suite(RunConfig(policy=b, suite="r2r", split=split, out=str(d), image_size=p.image_size), episodes=eps)
    for run in args.runs:
        run = Path(run)
        ck = checkpoint_of(run)
        for split, eps in sets.items():
            d = out / f"{run.name}{args.tag}-{split}"
            print(f"[study] {run.name} on {len(eps)} {split} episodes ({ck})", file=sys.stderr, flush=True)
            run_checkpoint(ck, suite="r2r", split=split, out=d, episodes=eps, batch=args.batch, action_interface=args.action_interface,
                           trace=False, progress=False, **({"threads": args.threads} if args.threads > 0 else {}),
                           **{k: v for k, v in (("goal_claim_min_prob", args.goal_claim_min_prob),
                                                 ("stop_confirmations", args.stop_confirmations),
                                                 ("turn_commitment", args.turn_commitment)) if v is not None})
    if args.no_summary or not args.runs:
        return 0
    md = [f"# Seed study: {', '.join(Path(r).name for r in args.runs)}; {args.episodes} {args.split} episodes of the `{args.preset}` "
          f"episode shape, fit on {args.fit} training episodes", ""]
    for split in sets:
        fwd = log_rows(out / f"forward-{split}")
        md += [f"## {split}", "", "| row | SR [95% CI] | OS | NE (m) | SPL | vs forward-only: only row / only forward, exact McNemar p |",
               "| --- | --- | --- | --- | --- | --- |"]
        srs = []
        for name in [f"{Path(r).name}{args.tag}" for r in args.runs] + ["forward", "random", "oracle"]:
            rows = log_rows(out / f"{name}-{split}")
            iv = metric_intervals(rows)
            cmp = compare_rows(rows, fwd) if name != "forward" else None
            summary["runs"].setdefault(name, {})[split] = {
                "metrics": {k: [v.value, v.lo, v.hi] for k, v in iv.items()},
                "vs_forward": cmp.to_dict() if cmp else None}
            if name not in ("forward", "random", "oracle"):
                srs.append(iv["SR"].value)
            c = f"{cmp.only_a} / {cmp.only_b}, p = {cmp.p_mcnemar:.3g} ({cmp.verdict})" if cmp else ""
            md.append(f"| {name} | {iv['SR'].fmt()} | {iv['OS'].fmt()} | {iv['NE'].fmt(2)} | {iv['SPL'].fmt()} | {c} |")
        if len(srs) > 1:
            lo, hi = seed_ci(srs)
            mean = sum(srs) / len(srs)
            summary.setdefault("seed_mean", {})[split] = {"SR": [mean, lo, hi], "seeds": srs}
            md.append(f"| **mean over {len(srs)} seeds** | {mean:.1f} [{lo:.1f}, {hi:.1f}] (Student t) | | | | |")
        md.append("")
        md += failure_table(out, split, [Path(r).name + args.tag for r in args.runs] + ["forward", "random"], summary)
        md += deferred_stop_table(out, split, [Path(r).name + args.tag for r in args.runs], summary)
        if args.baseline_runs:
            md += recipe_comparison(out, split, [r.rstrip("/") + args.tag for r in args.runs], args.baseline_runs, summary)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")
    (out / "summary.md").write_text("\n".join(md), encoding="utf-8")
    print("\n".join(md))
    return 0


def failure_table(out: Path, split: str, names: list[str], summary: dict) -> list[str]:
    """How the episodes of each row ended: success or the episode browser's failure cause
    (``eval.browser.failure_cause``: stopped 3 m or more from the goal, came within 3 m and never
    stopped, out of steps blocked by collisions, out of steps never within 3 m)."""
    from mobilevla.eval.browser import CAUSES, failure_cause
    from mobilevla.io import read_jsonl_values

    causes = ("stop_far", "passed_no_stop", "blocked", "timeout")
    md = [f"### How the episodes ended, {split}", "", "| row | success | " + " | ".join(CAUSES[c] for c in causes) + " |",
          "| --- | --- | " + " | ".join("---" for _ in causes) + " |"]
    res = summary.setdefault("endings", {}).setdefault(split, {})
    for name in names:
        counts = {"success": 0, **{c: 0 for c in causes}}
        for r in read_jsonl_values(out / f"{name}-{split}" / "episodes.jsonl"):
            counts[failure_cause(r) or "success"] += 1
        res[name] = counts
        md.append(f"| {name} | " + " | ".join(str(counts[k]) for k in ("success", *causes)) + " |")
    return md + [""]


def deferred_stop_table(out: Path, split: str, names: list[str], summary: dict) -> list[str]:
    """For rows played with a stop rule (``--stop-confirmations``; the episode log's
    ``deferred_stops``): the episodes in which a stop awaited its confirmation, those in which
    the next decision said stop again after the first such step, and all deferred stops. No
    table when no row deferred a stop."""
    from mobilevla.io import read_jsonl_values

    rows = {}
    for name in names:
        with_deferred = confirmed = total = 0
        for r in read_jsonl_values(out / f"{name}-{split}" / "episodes.jsonl"):
            steps = r.get("deferred_stops") or []
            if not steps:
                continue
            with_deferred += 1
            total += len(steps)
            nxt = steps[0] + 1  # said stop again: obeyed, or deferred once more (more than one confirmation)
            confirmed += nxt in steps or (nxt < len(r["actions"]) and r["actions"][nxt]["behavior"] == "stop")
        if with_deferred:
            rows[name] = {"episodes_with_deferred_stop": with_deferred, "first_confirmed_next": confirmed, "deferred_stops": total}
    if not rows:
        return []
    summary.setdefault("deferred_stops", {})[split] = rows
    md = [f"### Stops that awaited their confirmation, {split}", "",
          "| row | episodes with a deferred stop | of them, the next decision said stop again | deferred stops |", "| --- | --- | --- | --- |"]
    md += [f"| {n} | {c['episodes_with_deferred_stop']} | {c['first_confirmed_next']} | {c['deferred_stops']} |" for n, c in rows.items()]
    return md + [""]


def recipe_comparison(out: Path, split: str, runs: list[str], baselines: list[str], summary: dict) -> list[str]:
    """Each run against its baseline run (same seed) on the same episodes, and pooled: the
    (seed, episode) pairs of all seeds in one exact McNemar test. The baselines must have been
    played into ``out`` before (``--runs BASELINES --no-summary``), or be outcomes files
    (``mobilevla eval outcomes``, ``*.jsonl``) of the same split and episodes."""
    from mobilevla.eval.metrics import vln_rows_of_run
    from mobilevla.eval.stats import compare_rows

    md = [f"### Recipe against baseline recipe, same seed, {split}", "",
          "| run | baseline | SR run / baseline | only run / only baseline, exact McNemar p | SPL diff [95% CI] |", "| --- | --- | --- | --- | --- |"]
    pooled_a, pooled_b = [], []
    res = summary.setdefault("recipe_comparison", {}).setdefault(split, {})
    for k, (r, b) in enumerate(zip(runs, baselines)):
        base = Path(b) if b.endswith(".jsonl") else out / f"{Path(b).name}-{split}"  # an outcomes file, or a run played into out
        ra, rb = vln_rows_of_run(out / f"{Path(r).name}-{split}"), vln_rows_of_run(base)
        if not rb:
            raise SystemExit(f"{base}: no episodes logged")
        b = b.removesuffix(".jsonl").removesuffix(".outcomes")
        c = compare_rows(ra, rb, alpha=0.05)
        res[f"{Path(r).name} vs {Path(b).name}"] = c.to_dict()
        md.append(f"| {Path(r).name} | {Path(b).name} | {c.sr_a:.1f} / {c.sr_b:.1f} | {c.only_a} / {c.only_b}, p = {c.p_mcnemar:.3g} | "
                  f"{c.spl_diff['diff']:+.1f} [{c.spl_diff['lo']:+.1f}, {c.spl_diff['hi']:+.1f}] |")
        pooled_a += [{**x, "episode_id": f"s{k}-{x['episode_id']}"} for x in ra]
        pooled_b += [{**x, "episode_id": f"s{k}-{x['episode_id']}"} for x in rb]
    c = compare_rows(pooled_a, pooled_b, alpha=0.05)
    res["pooled"] = c.to_dict()
    md += [f"| **pooled ({len(runs)} seeds, {c.n} pairs)** | | {c.sr_a:.1f} / {c.sr_b:.1f} | {c.only_a} / {c.only_b}, p = {c.p_mcnemar:.3g} ({c.verdict} at p < 0.05) | |", ""]
    return md


if __name__ == "__main__":
    raise SystemExit(main())
