"""Deterministic corrections of teacher replies, applied only where the intended value is
unambiguous (Appendix B: "formatting or unit normalization issues"). Each returns the new
text and the names of the fixes it applied; text it cannot fix is returned unchanged.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

_FENCE = re.compile(r"^\s*```[a-zA-Z]*\s*\n?(.*?)\n?\s*```\s*$", re.DOTALL)
_TAG_CASE = re.compile(r"<\s*(/?)\s*(think|answer)\s*>", re.IGNORECASE)
# A number with an optional unit, as a teacher may write inside a velocity field.
_NUM_UNIT = re.compile(r"^\s*([-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?)\s*(m/s|cm/s|mm/s|rad/s|deg/s|degrees/s|°/s)?\s*$", re.IGNORECASE)


def fix_reply(text: str) -> tuple[str, list[str]]:
    """Whole-reply fixes: a code fence around everything; tag case or inner spaces (``<THINK>``)."""
    fixes = []
    m = _FENCE.match(text)
    if m and "<think>" in m.group(1).lower():
        text, _ = m.group(1), fixes.append("code-fence")
    new = _TAG_CASE.sub(lambda m: f"<{m.group(1)}{m.group(2).lower()}>", text)
    if new != text:
        fixes.append("tag-case")
    return new, fixes


def _unit_value(v: Any, angular: bool) -> tuple[Any, str | None]:
    if not isinstance(v, str):
        return v, None
    m = _NUM_UNIT.match(v)
    if not m:
        return v, None
    x, unit = float(m.group(1)), (m.group(2) or "").lower()
    if unit == "cm/s" and not angular:
        return x / 100.0, "unit-cm/s"
    if unit == "mm/s" and not angular:
        return x / 1000.0, "unit-mm/s"
    if unit in ("deg/s", "degrees/s", "°/s") and angular:
        return math.radians(x), "unit-deg/s"
    if unit in ("", "m/s") and not angular or unit in ("", "rad/s") and angular:
        return x, "number-string"
    return v, None  # a linear unit on omega or the reverse: ambiguous, left alone


def fix_step_answer(answer: str) -> tuple[str, list[str]]:
    """Normalise a step answer to ``{"velocity":[vx,vy,w],"behavior":b}`` where unambiguous."""
    fixes: list[str] = []
    m = _FENCE.match(answer)
    if m:
        answer, _ = m.group(1), fixes.append("code-fence")
    try:
        obj = json.loads(answer)
    except ValueError:
        return answer, fixes
    if not isinstance(obj, dict):
        return answer, fixes
    changed = False
    if "velocity" not in obj and all(k in obj for k in ("vx", "vy", "omega")):
        obj = {"velocity": [obj.pop("vx"), obj.pop("vy"), obj.pop("omega")], **obj}
        fixes.append("velocity-keys")
        changed = True
    vel = obj.get("velocity")
    if isinstance(vel, dict) and set(vel) == {"vx", "vy", "omega"}:
        obj["velocity"] = vel = [vel["vx"], vel["vy"], vel["omega"]]
        fixes.append("velocity-object")
        changed = True
    if isinstance(vel, list) and len(vel) == 3:
        for i, v in enumerate(vel):
            nv, fix = _unit_value(v, angular=(i == 2))
            if fix:
                vel[i] = nv
                fixes.append(fix)
                changed = True
    b = obj.get("behavior")
    if isinstance(b, str) and b != b.strip().lower().replace(" ", "_"):
        obj["behavior"] = b.strip().lower().replace(" ", "_")
        fixes.append("behavior-case")
        changed = True
    if not changed:
        return answer, fixes
    return json.dumps(obj, separators=(",", ":")), sorted(set(fixes))


_NAV_METRES = re.compile(r"^\s*move\s+forward\s+(\d+(?:\.\d+)?)\s*(m|meters?|metres?)\s*\.?\s*$", re.IGNORECASE)
_NAV_RAD = re.compile(r"^\s*turn\s+(left|right)\s+(\d+(?:\.\d+)?)\s*(rad|radians?)\s*\.?\s*$", re.IGNORECASE)


def fix_nav_command(text: str) -> tuple[str, list[str]]:
    """Metres -> centimetres, radians -> degrees, case and a trailing period: canonical text."""
    from ..types import NavCommand

    t = text.strip()
    fixes = []
    m = _NAV_METRES.match(t)
    if m:
        t, _ = f"move forward {float(m.group(1)) * 100:g} cm", fixes.append("unit-m")
    m = _NAV_RAD.match(t)
    if m:
        t, _ = f"turn {m.group(1).lower()} {round(math.degrees(float(m.group(2))), 1):g} degrees", fixes.append("unit-rad")
    try:
        canon = NavCommand.parse(t).text()
    except ValueError:
        return text, []
    if canon != text.strip() and not fixes:
        fixes.append("nav-format")
    return canon, fixes


def fix_plan(text: str) -> tuple[str, list[str]]:
    """Fix each ``; ``-separated command of an episode plan (behavior names pass through)."""
    parts = [p for p in re.split(r"\s*[;\n]\s*", text.strip()) if p]
    out, fixes = [], []
    for p in parts:
        q, f = fix_nav_command(p)
        if not f:
            q = p.strip().rstrip(".")
            if q != p.strip():
                f = ["nav-format"]
            if re.fullmatch(r"[A-Za-z][A-Za-z ]*", q) and q.lower() == q.lower().strip() and q != q.lower():
                q, f = q.lower(), ["nav-format"]
        out.append(q)
        fixes.extend(f)
    new = "; ".join(out)
    if new != text.strip() and not fixes:
        fixes.append("plan-format")
    return new, sorted(set(fixes))
