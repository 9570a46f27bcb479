"""GRPO rewards (the paper's R_mov, R_beh, R_fmt, and an optional R_goal), shaped like TRL reward functions.

Each reward takes the decoded ``completions`` (one string per sampled candidate) and keyword
context columns (lists aligned with ``completions``), and returns one ``float`` per
candidate, or ``None`` where the candidate cannot be scored (its input has no target for
that term). ``None`` is what TRL expects too; ``combine_rewards`` in ``grpo_math`` turns it
into NaN and a candidate for which every term is ``None`` gets zero advantage.

Context columns:
    pred_velocity:   (Vx, Vy, omega) the frozen decoder (or the answer parser) gives the candidate,
                     or None when no action could be obtained (e.g. unparsable answer text)
    target_velocity: (Vx*, Vy*, omega*) of the record, or None
    pred_behavior / target_behavior: behavior names, or None

R_mov: cosine similarity in the normalised command space u = (Vx/s_v, Vy/s_v, omega/s_omega)
(s_v = s_omega = 1 in the paper). Cosine is undefined when a vector is zero, so we define:

    * both vectors zero (a correct "stand still"): 1.0
    * exactly one zero (moving when it should stop, or stopping when it should move): 0.0
    * ``|u| < zero_tol`` counts as zero (default 1e-6 after normalisation)
    * a missing prediction (``pred_velocity`` None) with a target: 0.0 (scorable, wrong)
    * no target: None

R_beh: 1.0 when the predicted behavior equals the target, else 0.0 (None without target).
R_fmt: 1.0 when the completion is in F = ``<think>..</think><answer>..</answer>``
(``schema.is_well_formed``), else 0.0. Always scorable.

R_goal (not in the paper; off unless ``use_goal``): does the candidate's goal claim say what the
record's reference rationale says? The template rationale states it in one sentence, "The goal is
not in view yet." or "The goal is in view: the green stool, 5.3 m ahead to the right."
(``data.template_teacher``; "in sight" alike), read by ``goal_claim``. Context column
``target_goal_claim`` (the reference's ``GoalClaim``, or None):

    * no reference claim: None
    * the candidate states no claim, or the other one ("in" against "not"): 0.0
    * both "not": 1.0
    * both "in": 0.0 for another object, else max(0, 1 - |d - d*| / max(d*, 1 m))

Why: the policy's stops far from the goal follow a claim that the goal is about 1.5 m ahead where
it is about 5 m away; R_mov pays such a candidate 0 only on the records where the expert moves,
and every token of it shares one advantage.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from ..schema import is_well_formed

RewardFn = Callable[..., list]
ZERO_TOL = 1e-6


def command_cosine(
    pred: Sequence[float], target: Sequence[float], s_v: float = 1.0, s_omega: float = 1.0, zero_tol: float = ZERO_TOL
) -> float:
    """Cosine of (Vx/s_v, Vy/s_v, w/s_omega) vectors, with the zero cases defined in the module doc."""
    if s_v <= 0 or s_omega <= 0:
        raise ValueError(f"s_v and s_omega must be positive, got {s_v}, {s_omega}")
    if len(pred) != 3 or len(target) != 3:
        raise ValueError(f"velocities must be (Vx, Vy, omega), got {len(pred)} and {len(target)} numbers")
    u = (pred[0] / s_v, pred[1] / s_v, pred[2] / s_omega)
    w = (target[0] / s_v, target[1] / s_v, target[2] / s_omega)
    if not all(math.isfinite(x) for x in (*u, *w)):
        return 0.0  # a non-finite command is never right
    nu = math.sqrt(sum(x * x for x in u))
    nw = math.sqrt(sum(x * x for x in w))
    zu, zw = nu < zero_tol, nw < zero_tol
    if zu and zw:
        return 1.0
    if zu or zw:
        return 0.0
    c = sum(a * b for a, b in zip(u, w)) / (nu * nw)
    return max(-1.0, min(1.0, c))


# "The goal is not in view yet." / "The goal is in view: the green stool, 5.3 m ahead to the right."
_GOAL_CLAIM = re.compile(r"\bgoal is (?:(?P<no>not)\b|in (?:view|sight): the (?P<obj>[^,.]+), (?P<d>\d+(?:\.\d+)?) m\b)")


@dataclass(frozen=True)
class GoalClaim:
    """A rationale's goal claim: in view or not, and when in view the object and its distance."""

    in_view: bool
    target: str | None = None  # "green stool"
    distance_m: float | None = None


def goal_claim(text: str | None) -> GoalClaim | None:
    """The first goal claim of a rationale, or None when it states none."""
    m = _GOAL_CLAIM.search(text or "")
    if m is None:
        return None
    if m.group("no"):
        return GoalClaim(False)
    return GoalClaim(True, " ".join(m.group("obj").lower().split()), float(m.group("d")))


def goal_claim_match(pred: GoalClaim | None, target: GoalClaim) -> float:
    """R_goal of one candidate against a reference claim (the cases in the module doc)."""
    if pred is None or pred.in_view != target.in_view:
        return 0.0
    if not target.in_view:
        return 1.0
    if pred.target != target.target:
        return 0.0
    return max(0.0, 1.0 - abs(pred.distance_m - target.distance_m) / max(target.distance_m, 1.0))


def _column(kwargs: dict[str, Any], name: str, n: int) -> list:
    if name not in kwargs:
        raise KeyError(f"reward needs the context column {name!r}; got {sorted(kwargs)}")
    col = list(kwargs[name])
    if len(col) != n:
        raise ValueError(f"context column {name!r} has {len(col)} entries for {n} completions")
    return col


def movement_reward(
    completions: Sequence[str], *, s_v: float = 1.0, s_omega: float = 1.0, **kwargs: Any
) -> list[float | None]:
    """R_mov per candidate; needs ``pred_velocity`` and ``target_velocity`` columns."""
    preds = _column(kwargs, "pred_velocity", len(completions))
    targets = _column(kwargs, "target_velocity", len(completions))
    out: list[float | None] = []
    for p, t in zip(preds, targets):
        if t is None:
            out.append(None)
        elif p is None:
            out.append(0.0)
        else:
            out.append(command_cosine(p, t, s_v, s_omega))
    return out


def behavior_reward(completions: Sequence[str], **kwargs: Any) -> list[float | None]:
    """R_beh per candidate; needs ``pred_behavior`` and ``target_behavior`` columns."""
    preds = _column(kwargs, "pred_behavior", len(completions))
    targets = _column(kwargs, "target_behavior", len(completions))
    return [None if t is None else float(p is not None and p == t) for p, t in zip(preds, targets)]


def format_reward(completions: Sequence[str], **kwargs: Any) -> list[float | None]:
    """R_fmt per candidate: 1.0 for a well-formed ``<think>..</think><answer>..</answer>``."""
    return [float(is_well_formed(c)) for c in completions]


def goal_reward(completions: Sequence[str], **kwargs: Any) -> list[float | None]:
    """R_goal per candidate; needs the ``target_goal_claim`` column (``GoalClaim`` or None)."""
    targets = _column(kwargs, "target_goal_claim", len(completions))
    return [None if t is None else goal_claim_match(goal_claim(c), t) for c, t in zip(completions, targets)]


@dataclass
class RewardConfig:
    """Which terms are on (the reward-component ablation) and their weights (1.0, 1.0, 0.2; R_goal,
    not in the paper, off)."""

    use_mov: bool = True
    use_beh: bool = True
    use_fmt: bool = True
    use_goal: bool = False
    lambda_mov: float = 1.0
    lambda_beh: float = 1.0
    lambda_fmt: float = 0.2
    lambda_goal: float = 1.0
    s_v: float = 1.0
    s_omega: float = 1.0

    def functions(self) -> tuple[list[str], list[RewardFn], list[float]]:
        """Names, TRL-style functions and weights of the enabled terms."""
        names, fns, ws = [], [], []
        if self.use_mov:
            names.append("mov")
            fns.append(lambda c, **kw: movement_reward(c, s_v=self.s_v, s_omega=self.s_omega, **kw))
            ws.append(self.lambda_mov)
        if self.use_beh:
            names.append("beh")
            fns.append(behavior_reward)
            ws.append(self.lambda_beh)
        if self.use_fmt:
            names.append("fmt")
            fns.append(format_reward)
            ws.append(self.lambda_fmt)
        if self.use_goal:
            names.append("goal")
            fns.append(goal_reward)
            ws.append(self.lambda_goal)
        if not fns:
            raise ValueError("at least one reward term must be enabled (use_mov, use_beh, use_fmt, use_goal)")
        return names, fns, ws


def score(completions: Sequence[str], cfg: RewardConfig, **context: Any) -> tuple[list[str], list[list[float | None]], list[float]]:
    """Run every enabled reward. Returns names, per-function lists (K lists of len(completions)), weights."""
    names, fns, ws = cfg.functions()
    return names, [fn(completions, **context) for fn in fns], ws


__all__ = [
    "ZERO_TOL",
    "command_cosine",
    "movement_reward",
    "behavior_reward",
    "format_reward",
    "GoalClaim",
    "goal_claim",
    "goal_claim_match",
    "goal_reward",
    "RewardConfig",
    "score",
]
