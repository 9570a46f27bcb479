"""Open-loop step accuracy of a checkpoint on step records: where is competence lost?

    python scripts/step_accuracy.py --checkpoint CKPT --data runs/x/data/mobilevla_cot.jsonl \
        [--family g1] [--records 200] [--seed 0] [--out FILE.json]

For ``--records`` step records sampled (seeded) from the dataset, on the same records:

* teacher-forced: the label rationale is fed and the decoder reads it (``MobileVLAPolicy.forward``);
* generated: greedy reasoning, then the decoder (``act_batch``, as in closed loop).

Reported: behavior accuracy and stop recall; median |vx - vx*| and |omega - omega*|; on the
steps where the expert turns (|omega*| > 0.3): how often the decoder's omega has the expert's
sign, and how often the generated reasoning names the expert's side ("turning left", "curve
to the right", "turn left on the spot", ...), beside the label rationale's rate and beside a
policy that repeats the history's last turn; and how often the generated reasoning's claim that
the goal is in view ("The goal is in" / "not") matches the label's; and which behavior the
generated decision chose for each label behavior (``gen_behavior_confusion``).

Step records of unseen scenes: ``mobilevla data generate``-style expert trajectories on
val_unseen episodes, made with ``--val-unseen N --cache DIR`` (the demo preset's shape).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import sys
from collections import Counter
from pathlib import Path

SIDE = re.compile(r"\b(?:turning|curve to the|rotate in place to the|turn) (left|right)\b")
GOAL = re.compile(r"\bThe goal is (not|in) ")
TURN = 0.3  # rad/s: the expert "turns" above this


def side_of(text: str) -> str | None:
    m = SIDE.findall(text or "")
    return m[-1] if m else None


def goal_claim(text: str) -> str | None:
    """"in" / "not": the rationale's claim that the goal object is in view (template-v3 wording)."""
    m = GOAL.search(text or "")
    return m.group(1) if m else None


def last_turn(history) -> str | None:
    """The side of the last history entry when it is a turn ("turn left 15 degrees"), else None:
    what a policy that only repeats its last turn would choose."""
    if not isinstance(history, list) or not history or not isinstance(history[-1], dict):
        return None
    m = re.match(r"turn (left|right)", str(history[-1].get("nav_action", "")))
    return m.group(1) if m else None


def val_unseen_dataset(n: int, cache: Path, preset: str) -> Path:
    """Expert trajectories on val_unseen episodes 1..n and their step records (cached)."""
    ds = cache / "data" / "mobilevla_cot.jsonl"
    if ds.exists():
        return ds
    from mobilevla.data.config import DataConfig
    from mobilevla.data.engine import generate, load_sources
    from mobilevla.demo import PRESETS, tiny_vln_episodes
    from mobilevla.eval.model_policy import make_render_env
    from mobilevla.sim.expert import record_expert_trajectory

    p = PRESETS[preset]
    env = make_render_env("go2", p.image_size)
    folders = []
    try:
        for ep in tiny_vln_episodes("r2r", "val_unseen", n, p):
            d = cache / "trajectories" / ep.episode_id
            if not (d / "trajectory.json").exists():
                record_expert_trajectory(env, ep.spec, d, suite="r2r", visible_stop_m=p.expert_visible_stop_m)
            folders.append(str(d))
    finally:
        env.close()
    sources = load_sources(folders)
    for src in sources:  # the engine annotates train episodes only: these records are for diagnosis, never training
        src.traj.split = "train"
    return generate(sources, cache / "data", DataConfig(mix={"step": 1.0}), progress=False).dataset


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", help="a MobileVLA-CoT JSONL with step records")
    ap.add_argument("--val-unseen", type=int, default=0, help="instead of --data: expert records of this many val_unseen episodes")
    ap.add_argument("--cache", default="runs/exp/val-unseen-records")
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--family", default=None, help="only step records of this task family (provenance suite: r2r, rxr, quard, g1)")
    ap.add_argument("--records", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    import torch

    from mobilevla.model import MobileVLAPolicy
    from mobilevla.schema import CoTRecord, parse_output

    data = Path(args.data) if args.data else val_unseen_dataset(args.val_unseen, Path(args.cache), args.preset)
    recs = [CoTRecord.from_dict(json.loads(x)) for x in data.read_text().splitlines() if x.strip()]
    recs = [r for r in recs if r.granularity == "step" and r.action is not None]
    if args.family:
        recs = [r for r in recs if r.provenance.get("suite") == args.family]
        if not recs:
            raise SystemExit(f"{data}: no step records of the task family {args.family!r}")
    random.Random(args.seed).shuffle(recs)
    recs = recs[:args.records]
    pol = MobileVLAPolicy.from_pretrained(args.checkpoint)
    pol.eval()
    proc = pol.processor
    rows = []
    for k in range(0, len(recs), 16):
        chunk = recs[k:k + 16]
        exs = [proc.encode_record(r, root=data.parent, with_target=True) for r in chunk]
        with torch.inference_mode():
            tf = pol.forward(proc.collate(exs), run_decoder=True)
            gen_in = [proc.encode_record(r, root=data.parent, with_target=False) for r in chunk]
            batch = proc.collate(gen_in, padding_side="left")
            g = pol.generate(batch)
            dec = pol.decode_actions(g)
        for i, r in enumerate(chunk):
            a = r.action
            label_reason, _ = parse_output(r.output)
            tf_v = tf["velocity"][i].float().tolist()
            gen_v = dec.velocity[i].float().tolist()
            rows.append({
                "label": {"vx": a.velocity[0], "omega": a.velocity[2], "behavior": a.behavior, "side": side_of(label_reason),
                          "goal": goal_claim(label_reason), "last_turn": last_turn(r.history)},
                "tf": {"vx": tf_v[0], "omega": tf_v[2], "behavior": pol.vocab.name(int(tf["behavior_logits"][i].argmax()))},
                "gen": {"vx": gen_v[0], "omega": gen_v[2], "behavior": pol.vocab.name(int(dec.behavior_logits[i].argmax())),
                        "side": side_of(g.texts[i]), "goal": goal_claim(g.texts[i])},
            })
        print(f"  {len(rows)}/{len(recs)}", file=sys.stderr, flush=True)
    res = summarize(rows)
    res.update(checkpoint=args.checkpoint, data=str(data), records=len(rows), seed=args.seed)
    print(json.dumps(res, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1), encoding="utf-8")
    return 0


def summarize(rows: list[dict]) -> dict:
    import statistics as st

    out: dict = {}
    turns = [r for r in rows if abs(r["label"]["omega"]) > TURN]
    stops = [r for r in rows if r["label"]["behavior"] == "stop"]
    want = lambda r: "left" if r["label"]["omega"] > 0 else "right"  # noqa: E731
    for mode in ("tf", "gen"):
        out[mode] = {
            "behavior_acc": sum(r[mode]["behavior"] == r["label"]["behavior"] for r in rows) / max(1, len(rows)),
            "stop_recall": sum(r[mode]["behavior"] == "stop" for r in stops) / max(1, len(stops)),
            "vx_err_median": st.median(abs(r[mode]["vx"] - r["label"]["vx"]) for r in rows) if rows else None,
            "omega_err_median": st.median(abs(r[mode]["omega"] - r["label"]["omega"]) for r in rows) if rows else None,
            "turn_sign_acc": sum((r[mode]["omega"] > 0) == (r["label"]["omega"] > 0) for r in turns) / max(1, len(turns)),
        }
    out["turn_steps"] = len(turns)
    out["stop_steps"] = len(stops)
    out["label_reasoning_side_acc"] = sum(r["label"]["side"] == want(r) for r in turns) / max(1, len(turns))
    out["gen_reasoning_side_acc"] = sum(r["gen"]["side"] == want(r) for r in turns) / max(1, len(turns))
    # the heuristic "repeat the last turn of the history, else guess": is the history's cue used?
    out["last_turn_heuristic_side_acc"] = sum(1.0 if r["label"]["last_turn"] == want(r) else 0.5 if r["label"]["last_turn"] is None else 0.0
                                              for r in turns) / max(1, len(turns))
    # the goal-in-view claim ("The goal is in" / "not") of the generated reasoning against the label's
    claims = [r for r in rows if r["label"]["goal"] is not None]
    out["goal_claims"] = len(claims)
    out["gen_goal_claim_acc"] = sum(r["gen"]["goal"] == r["label"]["goal"] for r in claims) / max(1, len(claims))
    out["gen_goal_false_in"] = sum(r["gen"]["goal"] == "in" and r["label"]["goal"] == "not" for r in claims)
    out["gen_goal_missed_in"] = sum(r["gen"]["goal"] == "not" and r["label"]["goal"] == "in" for r in claims)
    out["label_goal_in"] = sum(r["label"]["goal"] == "in" for r in claims)
    # which behavior the generated decision chose for each label behavior ("locomotion -> reach": a
    # manipulation started while the expert walks)
    conf = Counter(f'{r["label"]["behavior"]} -> {r["gen"]["behavior"]}' for r in rows)
    out["gen_behavior_confusion"] = dict(sorted(conf.items()))
    return out


if __name__ == "__main__":
    raise SystemExit(main())
