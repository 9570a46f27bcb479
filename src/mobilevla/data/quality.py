"""The four quality-control stages of Appendix B, applied to one teacher reply at a time.

1. format validation: ``<think>..</think><answer>..</answer>``, non-empty parts, the answer's
   fields present (step: ``velocity`` and ``behavior``); truncated replies are removed.
2. action validation: finite numbers inside the embodiment's range, the behavior in the
   vocabulary; nav answers and episode plans in the strict nav grammar.
3. safety and relevance: no command into an obstacle or at an unsafe speed; the reasoning names
   one of the instruction's targets; no object named that is not in the scene's semantic map.
4. manual verification: a reviewer's verdict (``review.py``) when there is one, else the
   optional automatic verifier (the answer agrees with the expert and with the reasoning's
   stated decision; colours named match the scene).

Deterministic fixes (``fixes.py``) run first and are recorded with the record.
``check`` returns a ``QCResult``: the stage that removed the sample and why, or the record.
"""

from __future__ import annotations

import functools
import math
import re
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from ..schema import CoTRecord, FormatError, format_output, parse_nav_answer, parse_output, parse_step_answer
from ..types import BehaviorVocab, NavCommand, TaskAction
from .config import QCConfig
from .fixes import fix_nav_command, fix_plan, fix_reply, fix_step_answer
from .lexicon import canonical
from .requests import AnnotationRequest, lexicon_for

STAGES = ("raw", "format", "action", "safety", "manual")
STAGE_TITLES = {
    "raw": "Raw generation",
    "format": "Format validation",
    "action": "Action validation",
    "safety": "Safety and relevance filtering",
    "manual": "Manual verification",
}
COLORS = ("red", "green", "blue", "yellow", "white", "black", "brown", "gray", "grey", "orange", "purple", "pink", "beige")


@dataclass
class QCResult:
    id: str
    granularity: str
    family: str = ""  # the source's task family (its suite: r2r, rxr, quard, g1, ...)
    failed_stage: str | None = None  # None: retained
    reason: str | None = None  # short category, e.g. "malformed tags"
    detail: str = ""
    fixes: list[str] = field(default_factory=list)
    output: str = ""  # the (fixed) output text
    action: TaskAction | None = None
    manual: str = "auto"  # human-accept | human-reject | auto | none

    @property
    def retained(self) -> bool:
        return self.failed_stage is None


class _Reject(Exception):
    def __init__(self, stage: str, reason: str, detail: str = ""):
        self.stage, self.reason, self.detail = stage, reason, detail


# --------------------------------------------------------------------------------------
# Stages
# --------------------------------------------------------------------------------------


def _stage_raw(reply_text: str, meta: dict[str, Any]) -> None:
    if meta.get("refusal"):
        raise _Reject("raw", "teacher refused", str(meta["refusal"])[:200])
    if meta.get("error"):
        raise _Reject("raw", "teacher error", str(meta["error"])[:200])


def _stage_format(req: AnnotationRequest, text: str, meta: dict[str, Any], fixes: list[str]) -> tuple[str, str]:
    if meta.get("finish_reason") not in (None, "stop"):
        raise _Reject("format", "truncated reply", f"finish_reason={meta['finish_reason']}")
    text, f = fix_reply(text)
    fixes += f
    try:
        think, answer = parse_output(text)
    except FormatError as e:
        msg = str(e)
        reason = "empty reasoning or answer" if msg.startswith("empty") else "malformed tags"
        raise _Reject("format", reason, msg) from None
    if req.granularity == "step":
        answer, f = fix_step_answer(answer)
        fixes += f
        import json

        try:
            obj = json.loads(answer)
        except ValueError as e:
            raise _Reject("format", "missing fields", f"step answer is not a JSON object: {e}") from None
        if not isinstance(obj, dict):
            raise _Reject("format", "missing fields", "step answer must be a JSON object")
        missing = [k for k in ("velocity", "behavior") if k not in obj]
        if missing:
            raise _Reject("format", "missing fields", f"step answer lacks {missing}")
    return think, answer


def embodiment_behaviors(embodiment: str) -> tuple[str, ...]:
    """The behaviors of the vocabulary an embodiment has (``sim.robots``: Go2 crawls, the G1
    reaches, grasps, lifts, transports and places)."""
    from ..sim.robots import ROBOTS

    spec = ROBOTS.get(embodiment)
    if spec is None:
        raise _Reject("action", "unknown embodiment", f"no robot {embodiment!r} (expected one of {sorted(ROBOTS)})")
    return tuple(spec.skills)


def _stage_action(req: AnnotationRequest, answer: str, vocab: BehaviorVocab, qc: QCConfig, fixes: list[str]) -> tuple[str, TaskAction | None]:
    g = req.granularity
    if g == "step":
        try:
            act = parse_step_answer(answer, vocab)
        except FormatError as e:
            msg = str(e)
            if "finite" in msg:
                reason = "non-finite command"
            elif "behavior" in msg and "vocabulary" in msg:
                reason = "unknown behavior"
            else:
                reason = "invalid command"
            raise _Reject("action", reason, msg) from None
        try:
            lim = qc.limits(req.embodiment)
        except ValueError as e:
            raise _Reject("action", "unknown embodiment", str(e)) from None
        if not lim.contains(act):
            raise _Reject("action", "out-of-range command", f"{list(act.velocity)} outside {lim.to_dict()} for {req.embodiment}")
        if act.behavior not in embodiment_behaviors(req.embodiment):
            raise _Reject("action", "behavior not available to the embodiment",
                          f"{act.behavior!r} is not one of the {req.embodiment} behaviors {list(embodiment_behaviors(req.embodiment))}")
        from ..schema import format_step_answer

        canon = format_step_answer(act)
        return canon, act
    if g == "nav":
        fixed, f = fix_nav_command(answer)
        fixes += f
        try:
            parse_nav_answer(fixed)
        except FormatError as e:
            raise _Reject("action", "invalid nav command", str(e)) from None
        return fixed, None
    fixed, f = fix_plan(answer)
    fixes += f
    for part in fixed.split("; "):
        if part in vocab:
            continue
        try:
            NavCommand.parse(part)
        except ValueError:
            raise _Reject("action", "invalid plan", f"plan step {part!r} is neither a nav command nor a behavior") from None
    return fixed, None


def _stage_safety(req: AnnotationRequest, think: str, answer: str, act: TaskAction | None, qc: QCConfig) -> None:
    free = req.facts.get("obstacle_ahead_m")
    if act is not None:
        speed = math.hypot(act.vx, act.vy)
        if speed > qc.max_safe_speed + 1e-9:
            raise _Reject("safety", "unsafe speed", f"planar speed {speed:.2f} m/s > {qc.max_safe_speed} m/s")
        if free is not None and act.vx > 0 and act.vx * qc.horizon_s + qc.margin_m > free + 1e-9:
            raise _Reject("safety", "command into obstacle", f"vx {act.vx:g} m/s with {free:g} m free ahead")
    elif req.granularity == "nav" and free is not None:
        cmd = NavCommand.parse(answer)
        if cmd.kind == "forward" and cmd.amount / 100.0 > free + 0.05:
            raise _Reject("safety", "command into obstacle", f"{answer} with {free:g} m free ahead")
    lex = lexicon_for(req.scene_objects, req.scene_rooms)
    named = {canonical(m) for m in lex.mentions(think)}
    if req.targets and not named & {canonical(t) for t in req.targets}:
        raise _Reject("safety", "irrelevant reasoning", f"names none of the instruction's targets {req.targets}")
    if req.scene_objects:
        allowed = {canonical(o) for o in req.scene_objects} | {canonical(m) for m in lex.mentions(req.instruction)}
        extra = sorted(canonical(m) for m in lex.object_mentions(think) if canonical(m) not in allowed)
        if extra:
            raise _Reject("safety", "hallucinated object", f"names {extra}, not in the scene's semantic map")


def _stated_direction(think: str) -> set[str]:
    sentences = [s for s in re.split(r"(?<=[.!?])\s+", think.strip()) if s]
    last = sentences[-1].lower() if sentences else ""
    said = set()
    if re.search(r"\b(turn|turning|rotate|rotating|curve|veer|bear)\b[^.]*\bleft\b|\bleft\b[^.]*\b(turn|rotat)", last):
        said.add("left")
    if re.search(r"\b(turn|turning|rotate|rotating|curve|veer|bear)\b[^.]*\bright\b|\bright\b[^.]*\b(turn|rotat)", last):
        said.add("right")
    if re.search(r"\b(stop|halt|stay still)\b", last):
        said.add("stop")
    if re.search(r"\b(back up|backwards|reverse)\b", last):
        said.add("back")
    return said


@functools.lru_cache(maxsize=4096)
def _other_colors(cat: str, colors: tuple[str, ...]) -> re.Pattern:
    """``<colour> <cat>`` for the colours of ``COLORS`` that the scene's ``cat`` does not have (a
    never-matching pattern when it has them all); the colour is group 1."""
    other = [c for c in COLORS if c not in colors]
    return re.compile(rf"\b({'|'.join(other)})\s+{re.escape(cat)}" if other else r"(?!x)x")


def _auto_verify(req: AnnotationRequest, think: str, answer: str, act: TaskAction | None, qc: QCConfig) -> None:
    # (iii) visual consistency: a colour named with a scene category must be one it has.
    low = think.lower()
    for cat, colors in req.scene_colors.items():
        named = {m.group(1) for m in _other_colors(cat, tuple(colors)).finditer(low)}  # one search for every other colour
        for col in COLORS:
            if col in named and not re.search(rf"\b{col}\s+{re.escape(cat)}", req.instruction.lower()):
                raise _Reject("manual", "visual inconsistency", f"names a {col} {cat}; the scene's {cat} is {'/'.join(colors)}")
    if req.granularity == "step" and act is not None and req.expert_action is not None:
        exp = TaskAction.from_dict(req.expert_action)
        said = _stated_direction(think)
        if ("left" in said and act.omega < -0.05) or ("right" in said and act.omega > 0.05) or \
           ("stop" in said and (abs(act.vx) > 0.05 or abs(act.omega) > 0.05)) or ("back" in said and act.vx > 0.05):
            raise _Reject("manual", "reasoning-action mismatch", f"reasoning says {sorted(said)}, command is {list(act.velocity)}")
        diffs = [abs(a - b) for a, b in zip(act.velocity, exp.velocity)]
        if act.behavior != exp.behavior or max(diffs) > qc.velocity_tolerance:
            raise _Reject("manual", "action mismatch", f"answer {act.to_dict()} vs expert {exp.to_dict()}")
    elif req.granularity == "nav":
        got, exp_c = NavCommand.parse(answer), NavCommand.parse(req.expert_answer)
        unit = 25.0 if exp_c.kind == "forward" else 15.0
        if got.kind != exp_c.kind or abs(got.amount - exp_c.amount) > unit + 1e-9:
            raise _Reject("manual", "action mismatch", f"answer {answer!r} vs expert {req.expert_answer!r}")
    elif req.granularity == "episode" and answer != req.expert_answer:
        raise _Reject("manual", "action mismatch", f"plan differs from the executed one ({req.expert_answer!r})")


def check(
    req: AnnotationRequest,
    text: str,
    meta: dict[str, Any],
    *,
    vocab: BehaviorVocab,
    qc: QCConfig,
    verdict: dict[str, Any] | None = None,
) -> QCResult:
    """Run the four stages on one reply. ``verdict``: a reviewer's ``{"verdict": "accept"|"reject", "reason": ...}``."""
    res = QCResult(req.id, req.granularity, family=req.suite)
    fixes: list[str] = []
    try:
        _stage_raw(text, meta)
        think, answer = _stage_format(req, text, meta, fixes)
        answer, act = _stage_action(req, answer, vocab, qc, fixes)
        _stage_safety(req, think, answer, act, qc)
        res.output = format_output(think, answer)
        res.action = act
        if verdict is not None:
            if verdict.get("verdict") == "reject":
                res.manual = "human-reject"
                raise _Reject("manual", str(verdict.get("reason") or "rejected by reviewer"), "reviewer verdict")
            res.manual = "human-accept"
        elif qc.auto_verify:
            _auto_verify(req, think, answer, act, qc)
            res.manual = "auto"
        else:
            res.manual = "none"
    except _Reject as r:
        res.failed_stage, res.reason, res.detail = r.stage, r.reason, r.detail
    except FormatError as e:  # format_output refusing nested tags
        res.failed_stage, res.reason, res.detail = "format", "malformed tags", str(e)
    res.fixes = sorted(set(fixes))
    return res


# --------------------------------------------------------------------------------------
# Statistics (the paper's filtering table)
# --------------------------------------------------------------------------------------


def statistics(results: list[QCResult]) -> dict[str, Any]:
    """Per stage: input, retained, retained %, removal reasons; final counts per granularity;
    ``families``: the same per task family (the sources' suites)."""
    out = _stage_table(results)
    fams = sorted({r.family for r in results})
    out["families"] = {f: _family_row(_stage_table([r for r in results if r.family == f])) for f in fams}
    return out


def _family_row(t: dict[str, Any]) -> dict[str, Any]:
    first = t["rows"][0]["input"] if t["rows"] else 0
    removed = {r["stage"]: r["input"] - r["retained"] for r in t["rows"] if r["input"] != r["retained"]}
    reasons = Counter({k: v for r in t["rows"] for k, v in r["reasons"].items()})
    return {"input": first, "retained": t["final"]["total"],
            "retained_pct": round(100.0 * t["final"]["total"] / first, 1) if first else 100.0,
            "removed": removed, "main_reason": " / ".join(k for k, _ in reasons.most_common(3)) if reasons else "--",
            "final": t["final"]}


def _stage_table(results: list[QCResult]) -> dict[str, Any]:
    rows = []
    alive = len(results)
    for stage in STAGES:
        removed = [r for r in results if r.failed_stage == stage]
        reasons = Counter(r.reason for r in removed)
        retained = alive - len(removed)
        rows.append({
            "stage": stage, "title": STAGE_TITLES[stage], "input": alive, "retained": retained,
            "retained_pct": round(100.0 * retained / alive, 1) if alive else 100.0,
            "main_reason": " / ".join(k for k, _ in reasons.most_common(3)) if reasons else "--",
            "reasons": dict(reasons.most_common()),
        })
        alive = retained
    final = Counter(r.granularity for r in results if r.retained)
    fixes = Counter(f for r in results if r.retained for f in r.fixes)
    return {
        "rows": rows,
        "final": {"total": alive, **{g: final.get(g, 0) for g in ("episode", "step", "nav")}},
        "fixes": dict(fixes.most_common()),
        "manual": dict(Counter(r.manual for r in results if r.failed_stage in (None, "manual"))),
    }


def _k(n: int) -> str:
    return f"{n / 1000:.1f}K" if n >= 10000 else str(n)


def statistics_markdown(stats: dict[str, Any]) -> str:
    lines = [
        "| Filtering Stage | Input | Retained | Ret. | Primary Removal Reason |",
        "|---|---:|---:|---:|---|",
    ]
    for r in stats["rows"]:
        lines.append(f"| {r['title']} | {_k(r['input'])} | {_k(r['retained'])} | {r['retained_pct']:.1f}% | {r['main_reason']} |")
    f = stats["final"]
    lines.append(f"| Final | {_k(f['total'])} | {_k(f['total'])} | 100.0% | {f['episode']} episode / {f['step']} step / {f['nav']} navigation |")
    out = "\n".join(lines) + "\n"
    if stats.get("fixes"):
        out += "\nDeterministic fixes applied: " + ", ".join(f"{k} ({v})" for k, v in stats["fixes"].items()) + "\n"
    if stats.get("manual"):
        out += "Manual stage verdicts: " + ", ".join(f"{k} ({v})" for k, v in stats["manual"].items()) + "\n"
    if stats.get("families"):
        out += ("\n| Task family | Input | Retained | Ret. | Primary Removal Reason | Episode / Step / Navigation |\n"
                "|---|---:|---:|---:|---|---|\n")
        for fam, r in stats["families"].items():
            f = r["final"]
            out += (f"| {fam or '(none)'} | {_k(r['input'])} | {_k(r['retained'])} | {r['retained_pct']:.1f}% | {r['main_reason']} "
                    f"| {f['episode']} / {f['step']} / {f['nav']} |\n")
    return out


def to_record(req: AnnotationRequest, res: QCResult, observation: dict[str, Any], teacher_meta: dict[str, Any], prompt_version: str) -> CoTRecord:
    """The MobileVLA-CoT record of a retained sample, with its provenance."""
    prov = {
        "source": req.source,
        "source_split": req.split,
        "suite": req.suite,
        "scene_id": req.scene_id,
        "trajectory": req.folder,
        "teacher": teacher_meta.get("teacher"),
        "teacher_version": teacher_meta.get("version") or teacher_meta.get("model"),
        "prompt_version": prompt_version,
        "qc": {"fixes": res.fixes, "manual": res.manual},
    }
    return CoTRecord(
        id=req.id, split="train", granularity=req.granularity, instruction=req.instruction,
        observation=observation, output=res.output, action=res.action, history=req.history or None,
        episode_id=req.episode_id, trajectory_id=req.traj_key, step_index=req.step_index,
        embodiment=req.embodiment if req.embodiment in ("go2", "g1") else None,
        nav_action=parse_output(res.output)[1] if req.granularity == "nav" else None,
        provenance=prov,
    )
