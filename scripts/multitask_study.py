"""Score multitask demo runs (one per training seed) on every suite, with CIs and paired tests.

    python scripts/multitask_study.py --runs runs/exp/multitask-s0 runs/exp/multitask-s1 runs/exp/multitask-s2 \
        --nav-only runs/exp/eval-test/vis2400-s0-test runs/exp/eval-test/vis2400-s1-test runs/exp/eval-test/vis2400-s2-test \
        --out runs/exp/multitask-study

Reads what ``mobilevla demo --experiment multitask`` played into each run's ``eval/`` folder
(``model-decoder-<suite>-f0``, ``random-<suite>-f0``, ``forward-<suite>-f0``, ``oracle-<suite>-f0``)
and nothing else: it plays no episode. Per seed and suite: the success rate that the suite's
table headlines (R2R-style and RxR-style: SR; QUARD: the average over its six tasks, which with
equal episodes per task is the rate over all episodes; G1: the Full average over the three
scenarios, likewise) with a Wilson interval, and exact McNemar against random and forward-only
on the same episodes. Over seeds: the mean with a Student-t interval, and one McNemar test on
all (seed, episode) pairs. ``--nav-only``: the navigation-only policy's R2R-style test logs of
the same seeds (same episodes): the paired test per seed and pooled, and whether the
multitask seed mean lies in the navigation-only seed mean's interval.
``summary.json`` / ``summary.md`` go to ``--out``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

SUITES = (("r2r", "R2R-style SR"), ("rxr", "RxR-style SR"), ("quard", "QUARD average"), ("g1", "G1 Full average"))
ALPHA = 0.01  # the level of the claims


def _tagged(rows: list[dict], k: int) -> list[dict]:
    return [{**r, "episode_id": f"s{k}-{r['episode_id']}"} for r in rows]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", required=True, help="multitask demo run folders, one per training seed")
    ap.add_argument("--nav-only", nargs="*", default=[], help="the navigation-only policy's R2R-style test logs, one per --runs entry")
    ap.add_argument("--model", default="model-decoder")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if args.nav_only and len(args.nav_only) != len(args.runs):
        ap.error(f"--nav-only needs one log folder per --runs entry ({len(args.runs)}), got {len(args.nav_only)}")

    from mobilevla.eval.metrics import suite_rows_of_run
    from mobilevla.eval.stats import compare_rows, metric_intervals, seed_ci

    runs = [Path(r) for r in args.runs]
    summary: dict = {"runs": [str(r) for r in runs], "alpha": ALPHA, "suites": {}}
    md = [f"# Multitask study: {len(runs)} training seeds, test split", "",
          "Success rate in % [95% Wilson interval]; vs random / vs forward-only: episodes solved by the model only / "
          f"by the baseline only, exact McNemar p (verdict at p < {ALPHA}).", ""]
    for suite, title in SUITES:
        rows = {name: [suite_rows_of_run(r / "eval" / f"{name}-{suite}-f0") for r in runs]
                for name in (args.model, "random", "forward", "oracle")}
        if not all(rows[args.model]):
            missing = [str(r) for r, x in zip(runs, rows[args.model]) if not x]
            md += [f"## {title}", "", f"not measured: no `{args.model}-{suite}-f0` log in {', '.join(missing)}", ""]
            continue
        res: dict = {"seeds": []}
        md += [f"## {title}", "", "| seed | model | random | forward-only | oracle | vs random | vs forward-only |",
               "| --- | --- | --- | --- | --- | --- | --- |"]

        pooled: dict[str, list[dict]] = {name: [] for name in rows}
        for k, run in enumerate(runs):
            seed_res = {"run": str(run), "episodes": len(rows[args.model][k])}
            cells = []
            for name in rows:
                rs = rows[name][k]
                sr = metric_intervals(rs, ("SR",))["SR"] if rs else None  # Wilson
                seed_res[name] = sr.value if sr else None
                cells.append(sr.fmt() if sr else "")
                pooled[name] += _tagged(rs, k)
            vs = []
            for b in ("random", "forward"):
                c = compare_rows(rows[args.model][k], rows[b][k], alpha=ALPHA)
                seed_res[f"vs_{b}"] = c.to_dict()
                vs.append(f"{c.only_a} / {c.only_b}, p = {c.p_mcnemar:.2g} ({c.verdict})")
            res["seeds"].append(seed_res)
            md.append(f"| {run.name} | " + " | ".join(cells) + " | " + " | ".join(vs) + " |")
        srs = [s[args.model] for s in res["seeds"]]
        if len(srs) > 1:
            lo, hi = seed_ci(srs)
            res["seed_mean"] = [sum(srs) / len(srs), lo, hi]
            vs = []
            for b in ("random", "forward"):
                c = compare_rows(pooled[args.model], pooled[b], alpha=ALPHA)
                res[f"pooled_vs_{b}"] = c.to_dict()
                vs.append(f"{c.only_a} / {c.only_b}, p = {c.p_mcnemar:.2g} ({c.verdict})")
            md.append(f"| **mean over {len(srs)} seeds** (Student t); pooled pairs | {sum(srs) / len(srs):.1f} [{lo:.1f}, {hi:.1f}] | | | | "
                      + " | ".join(vs) + " |")
        md.append("")
        if suite == "r2r" and args.nav_only:
            md += nav_only_comparison(rows[args.model], [Path(x) for x in args.nav_only], runs, res)
        summary["suites"][suite] = res
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")
    (out / "summary.md").write_text("\n".join(md), encoding="utf-8")
    print("\n".join(md))
    return 0


def nav_only_comparison(mine: list[list[dict]], logs: list[Path], runs: list[Path], res: dict) -> list[str]:
    """The multitask policy's R2R-style rows against the navigation-only policy's, same seed and
    episodes: exact McNemar per seed and pooled, and the seed means with their intervals."""
    from mobilevla.eval.metrics import suite_rows_of_run
    from mobilevla.eval.stats import compare_rows, metric_intervals, seed_ci

    md = ["### R2R-style: multitask against navigation-only (same seed, same episodes)", "",
          "| seed | navigation-only log | SR multitask / navigation-only | navigation-only 95% CI | only multitask / only navigation-only, exact McNemar p |",
          "| --- | --- | --- | --- | --- |"]
    pa: list[dict] = []
    pb: list[dict] = []
    nav_srs = []
    out = res.setdefault("vs_nav_only", {"seeds": []})
    for k, (rows, log, run) in enumerate(zip(mine, logs, runs)):
        theirs = suite_rows_of_run(log)
        if not theirs:
            raise SystemExit(f"{log}: no episodes.jsonl (the navigation-only policy's R2R-style test log)")
        c = compare_rows(rows, theirs, alpha=0.05)
        iv = metric_intervals(theirs, ("SR",))["SR"]
        nav_srs.append(c.sr_b)
        out["seeds"].append({"run": str(run), "log": str(log), **c.to_dict(), "nav_only_ci": [iv.lo, iv.hi]})
        md.append(f"| {run.name} | {log} | {c.sr_a:.1f} / {c.sr_b:.1f} | [{iv.lo:.1f}, {iv.hi:.1f}] | "
                  f"{c.only_a} / {c.only_b}, p = {c.p_mcnemar:.2g} |")
        pa += _tagged(rows, k)
        pb += _tagged(theirs, k)
    if len(nav_srs) > 1:
        c = compare_rows(pa, pb, alpha=0.05)
        lo, hi = seed_ci(nav_srs)
        mean = sum(nav_srs) / len(nav_srs)
        mine_mean = res["seed_mean"][0]
        out["pooled"] = c.to_dict()
        out["nav_only_seed_mean"] = [mean, lo, hi]
        out["multitask_seed_mean_within"] = lo <= mine_mean <= hi
        md.append(f"| **pooled ({c.n} pairs)** | | {c.sr_a:.1f} / {c.sr_b:.1f} | seed mean {mean:.1f} [{lo:.1f}, {hi:.1f}] (Student t) | "
                  f"{c.only_a} / {c.only_b}, p = {c.p_mcnemar:.2g} ({c.verdict} at p < 0.05) |")
        md.append("")
        md.append(f"The multitask seed mean {mine_mean:.1f} is {'within' if out['multitask_seed_mean_within'] else 'outside'} "
                  f"the navigation-only seed mean's 95% interval [{lo:.1f}, {hi:.1f}]"
                  + ("" if mine_mean >= mean else f"; it is {mean - mine_mean:.1f} SR points lower") + ".")
    md.append("")
    return md


if __name__ == "__main__":
    raise SystemExit(main())
