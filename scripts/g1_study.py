"""Score G1 evaluation runs (one per training seed) with CIs and pooled paired tests.

    python scripts/g1_study.py --runs runs/exp/eval-val_unseen/mtbeh-s{0,1,2}-g1 \
        --baseline forward=runs/exp/eval-val_unseen/forward-g1 \
        --baseline 4000-steps=runs/exp/eval-val_unseen/mtbeh-s0-g1,runs/exp/eval-val_unseen/mtbeh-s1-g1,runs/exp/eval-val_unseen/mtbeh-s2-g1 \
        [--out summary.json]

Reads the ``episodes.jsonl`` that ``mobilevla eval run --suite g1`` writes and plays nothing.
Per run: the Full success with its Wilson interval, Nav. per scenario, the failure attribution,
the share of each behavior among the decisions, the first manipulation behavior (the median
step and the number of trials that have one) and, at that step, how often the reasoning claims
the goal in view and how often that claim is made more than ``--far-m`` from the goal (the
geodesic distance the log records), and how many decisions' reasoning opens with a sentence
("Now: ...") and how many of those with one of the trial's own instruction parts
(``tasks.manipulation.g1_instruction_parts``), and the closest approach to the site (the least
geodesic distance logged): the trials that came within 1 m and within 2 m, and its median. Per ``--baseline NAME=RUN[,RUN...]`` (one run shared by every
``--runs`` entry, or one per entry, same trials): exact McNemar on Full and on Nav. success, and on
coming within 1 m and 2 m of the site, over all (seed, trial) pairs. A baseline may also be an
outcomes file (``mobilevla eval outcomes``: ``Nav`` and ``SR`` per trial); it has no distances, so
the closest-approach tests are left out against it.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from collections import Counter
from pathlib import Path

SCENARIOS = ("tabletop", "shelf", "cluttered")
CLAIM = re.compile(r"\bgoal is in (?:view|sight)\b")
MOVING = ("locomotion", "stop")


def load_run(run: Path) -> dict[str, dict]:
    """episode_id -> row of ``run/episodes.jsonl``; a missing file or a row without the G1 fields
    is an error naming the file and line."""
    log = Path(run) / "episodes.jsonl"
    if not log.is_file():
        raise SystemExit(f"g1_study: {log}: no such file (a `mobilevla eval run --suite g1` folder?)")
    rows: dict[str, dict] = {}
    for i, line in enumerate(log.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError as e:
            raise SystemExit(f"g1_study: {log}:{i}: not JSON ({e.msg})") from None
        missing = [k for k in ("episode_id", "scenario", "success", "nav_success", "actions") if k not in r]
        if missing:
            raise SystemExit(f"g1_study: {log}:{i}: not a G1 episode row (no {', '.join(missing)})")
        rows[r["episode_id"]] = r
    if not rows:
        raise SystemExit(f"g1_study: {log}: no episodes logged yet")
    return rows


def load_outcomes(path: Path) -> dict[str, dict]:
    """episode_id -> ``{"success", "nav_success"}`` of a G1 outcomes file (``mobilevla eval
    outcomes``); a line that is not a G1 outcome is an error naming the file and line."""
    from mobilevla.eval.metrics import suite_rows_of_run

    try:
        recs = suite_rows_of_run(path)
    except ValueError as e:
        raise SystemExit(f"g1_study: {e}") from None
    rows: dict[str, dict] = {}
    for i, r in enumerate(recs, 1):
        if "Nav" not in r or "scenario" not in r:
            raise SystemExit(f"g1_study: {path}:{i}: not a G1 outcome (no {'Nav' if 'Nav' not in r else 'scenario'})")
        rows[r["episode_id"]] = {"episode_id": r["episode_id"], "scenario": r["scenario"], "success": r["SR"] >= 0.5,
                                 "nav_success": r["Nav"] >= 0.5}
    if not rows:
        raise SystemExit(f"g1_study: {path}: no outcomes")
    return rows


def load_baseline(path: Path) -> dict[str, dict]:
    """A baseline run: an evaluation folder (``load_run``) or an outcomes file (``load_outcomes``)."""
    return load_outcomes(path) if path.is_file() else load_run(path)


def first_manipulation(row: dict) -> int | None:
    """The index of the first decision whose behavior is neither locomotion nor stop."""
    return next((i for i, a in enumerate(row["actions"]) if a.get("behavior") not in MOVING), None)


APPROACH_M = (1.0, 2.0)


def closest(row: dict) -> float | None:
    """The least geodesic distance to the site over the trial's logged decisions (None: none logged)."""
    geo = row.get("geodesic_distances") or []
    return min(geo) if geo else None


def within(d: float | None, m: float) -> bool:
    """Whether a closest approach ``d`` (``closest``; None: none logged) is nearer than ``m``."""
    return d is not None and d < m


def run_summary(rows: dict[str, dict], far_m: float = 1.0) -> dict:
    from mobilevla.eval.metrics import G1Outcome, g1_rates
    from mobilevla.eval.stats import wilson_ci

    n = len(rows)
    full = sum(bool(r["success"]) for r in rows.values())
    rates = g1_rates(G1Outcome(r["scenario"], r.get("task", ""), bool(r["nav_success"]), bool(r.get("manip_success")), r.get("failure"))
                     for r in rows.values())
    nav = {sc: 100.0 * rates[sc]["Nav"] if sc in rates else None for sc in SCENARIOS}
    behaviors = Counter(a.get("behavior") for r in rows.values() for a in r["actions"])
    decisions = sum(behaviors.values())
    firsts, claims, far = [], 0, 0
    for r in rows.values():
        i = first_manipulation(r)
        if i is None:
            continue
        firsts.append(i)
        reasoning = r.get("reasoning") or []
        if i < len(reasoning) and CLAIM.search(reasoning[i] or ""):
            claims += 1
            geo = r.get("geodesic_distances") or []
            far += i < len(geo) and geo[i] > far_m
    opened, own = opening_sentences(rows)
    nearest = [closest(r) for r in rows.values()]
    logged = [d for d in nearest if d is not None]
    lo, hi = wilson_ci(full, n)
    return {
        "trials": n, "full": full, "full_pct": 100.0 * full / n, "full_ci": [100 * lo, 100 * hi],
        "nav_successes": sum(bool(r["nav_success"]) for r in rows.values()), "nav_pct": nav,
        "failures": dict(Counter(r.get("failure") for r in rows.values() if not r["success"]).most_common()),
        "behavior_pct": {b: 100.0 * c / decisions for b, c in behaviors.most_common()} if decisions else {},
        "first_manipulation": {"trials": len(firsts), "median_step": statistics.median(firsts) if firsts else None,
                               "goal_claims": claims, f"claims_over_{far_m:g}_m": far},
        "openings": {"decisions": decisions, "opened": opened, "own_sentence": own},
        "closest_approach": {**{f"within_{m:g}_m": sum(within(d, m) for d in nearest) for m in APPROACH_M},
                             "median_m": statistics.median(logged) if logged else None},
    }


def opening_sentences(rows: dict[str, dict]) -> tuple[int, int]:
    """(decisions whose reasoning opens with "Now: <sentence>", those whose sentence is one of
    the trial's own instruction parts)."""
    from mobilevla.history import part_phrase, reasoning_part
    from mobilevla.tasks.manipulation import g1_instruction_parts

    opened = own = 0
    for r in rows.values():
        mine = {part_phrase(p) for p, _ in g1_instruction_parts(r.get("instruction") or "")}
        for text in r.get("reasoning") or []:
            sentence = reasoning_part(text)
            if sentence is not None:
                opened += 1
                own += sentence in mine
    return opened, own


def pooled(runs: list[dict[str, dict]], bases: list[dict[str, dict]], names: list[str], base_names: list[str]) -> dict:
    """Exact McNemar on Full and Nav. success over every (run, trial) pair, and on the closest
    approach where both sides logged their distances (None otherwise: an outcomes file)."""
    from mobilevla.eval.stats import mcnemar_exact

    a_full, b_full, a_nav, b_nav = [], [], [], []
    logged = all("geodesic_distances" in r for base in bases for r in base.values())
    a_near: list[float | None] = []  # each pair's closest approaches, where the baseline logged them
    b_near: list[float | None] = []
    for rows, base, name, bname in zip(runs, bases, names, base_names):
        if set(rows) != set(base):
            only = sorted(set(rows) ^ set(base))[:3]
            raise SystemExit(f"g1_study: {name} and {bname} hold different trials (e.g. {only}); compare runs of the same split")
        for k in rows:
            a_full.append(bool(rows[k]["success"]))
            b_full.append(bool(base[k]["success"]))
            a_nav.append(bool(rows[k]["nav_success"]))
            b_nav.append(bool(base[k]["nav_success"]))
            if logged:
                a_near.append(closest(rows[k]))
                b_near.append(closest(base[k]))
    return {"pairs": len(a_full), "full": mcnemar_exact(a_full, b_full), "nav": mcnemar_exact(a_nav, b_nav),
            **{f"within_{m:g}_m": mcnemar_exact([within(d, m) for d in a_near], [within(d, m) for d in b_near]) if logged else None
               for m in APPROACH_M}}


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def _fmt2(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", required=True, help="G1 evaluation folders, one per training seed")
    ap.add_argument("--baseline", action="append", default=[], metavar="NAME=RUN[,RUN...]",
                    help="a baseline: one folder (or outcomes file) for every --runs entry, or one per entry")
    ap.add_argument("--far-m", type=float, default=1.0, help="a goal claim this far from the goal counts as false")
    ap.add_argument("--out", default=None, help="write the summary as JSON here")
    args = ap.parse_args(argv)

    names = [str(r) for r in args.runs]
    runs = [load_run(Path(r)) for r in args.runs]
    summary: dict = {"runs": {n: run_summary(r, args.far_m) for n, r in zip(names, runs)}, "baselines": {}}
    print("| run | G1 Full [95% CI] | Nav. tabletop / shelf / cluttered | failures | first manipulation: trials, median step, goal claims (far) "
          "| decisions opening with a sentence (its own) | within 1 m / 2 m of the site, median closest (m) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for n, s in summary["runs"].items():
        fm, ca = s["first_manipulation"], s["closest_approach"]
        print(f"| {n} | {s['full_pct']:.1f} [{s['full_ci'][0]:.1f}, {s['full_ci'][1]:.1f}] ({s['full']} of {s['trials']}) "
              f"| {' / '.join(_fmt(s['nav_pct'][sc]) for sc in SCENARIOS)} "
              f"| {', '.join(f'{k} {v}' for k, v in s['failures'].items())} "
              f"| {fm['trials']}, {fm['median_step']}, {fm['goal_claims']} ({fm[f'claims_over_{args.far_m:g}_m']}) "
              f"| {s['openings']['opened']} of {s['openings']['decisions']} ({s['openings']['own_sentence']}) "
              f"| {ca['within_1_m']} / {ca['within_2_m']}, {_fmt2(ca['median_m'])} |")
    for spec in args.baseline:
        bname, sep, folders = spec.partition("=")
        paths = [p for p in folders.split(",") if p]
        if not sep or not bname or not paths:
            ap.error(f"--baseline {spec!r}: expected NAME=RUN or NAME=RUN,RUN,...")
        if len(paths) not in (1, len(runs)):
            ap.error(f"--baseline {bname}: {len(paths)} folders; give 1 or one per --runs entry ({len(runs)})")
        bases = [load_baseline(Path(p)) for p in paths]
        bases, bnames = (bases * len(runs), paths * len(runs)) if len(bases) == 1 else (bases, paths)
        res = pooled(runs, bases, names, bnames)
        res["runs"] = paths
        summary["baselines"][bname] = res
        f, v = res["full"], res["nav"]
        print(f"pooled against {bname} ({res['pairs']} pairs): Full only runs {f['only_a']} / only {bname} {f['only_b']}, "
              f"exact McNemar p = {f['p']:.3g}; Nav. {v['only_a']} / {v['only_b']}, p = {v['p']:.3g}; "
              + ("; ".join(f"within {m:g} m {w['only_a']} / {w['only_b']}, p = {w['p']:.3g}"
                           for m, w in ((m, res[f"within_{m:g}_m"]) for m in APPROACH_M))
                 if res["within_1_m"] is not None else "closest approach: not in the baseline's outcomes"))
    if args.out:
        Path(args.out).write_text(json.dumps(summary, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
