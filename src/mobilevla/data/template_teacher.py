"""The offline, deterministic template teacher (the paper's "Template-CoT" source).

Its reasoning is built only from what the simulator labelled (objects in view with bearing and
distance, whether the goal object is among them, the room, the free distance ahead, the executed
action; the route's progress, the goal distance and the next bend only when the request carries
them, ``data.step_facts=privileged``), with phrasing varied by a generator seeded from the sample
id: the same sample always gets the same text.

Every decision the text states is made by one token shared by all of its phrasings, written
before anything uncertain. The goal's visibility is "The goal is" + "not" / "in", and the
step's decision opens with "So" (a move) or "I" (the stop). Why: where one outcome is phrased
with the goal's name ("The green stool is not in view yet") and the other with one word ("The
goal is in view"), a small model's probability of the first is split over the colour words
(white 0.18, black 0.14, gray 0.10, ... green 0.06 after "The" on a step-1 training record)
while the second is one token ("goal", 0.25), so greedy decoding claims the goal in view, and
stops: at 28 of 64 training records of steps 1-4 where the labels did so at 4.
"""

from __future__ import annotations

import hashlib
import random
from typing import Any

from ..history import PART_PREFIX, part_phrase
from ..schema import format_output
from .config import check_goal_claim_range
from .teacher_base import TeacherReply

TEMPLATE_VERSION = "template-v3"  # v2: says whether the goal object is in view; v3: one decision token (module doc)
# The goal-check layout (``TeacherConfig.goal_check``): a step / nav rationale names the goal with
# its colour ("... get to the beige chair ..."), lists the objects in view (the goal among them
# whenever it is in view), and only then says whether the goal is in view. The claim then follows
# from two earlier sentences of the same text (the named goal, the listed objects) instead of being
# read off the image before anything else is said: without it, 54 of a policy's 103 stops far from
# the goal claimed an object of the goal's category in another colour (tools/stop_claims.py).
GOAL_CHECK_VERSION = TEMPLATE_VERSION + "-goal-check"
# The instruction's part (``TeacherConfig.instruction_part``): a step / nav rationale opens with the
# sentence of the instruction being carried out ("Now: turn left at the white shelf."; the
# request's fact ``instruction_part``, tasks.instructions.current_part). Why: the first action turns
# the side the instruction's first sentence names in 130 of 196 val_unseen episodes, and the policy
# turned that side at its first step in 52-73% of them (chance is 50%): the turn was not read off the
# text. Written first, the sentence is copied from the instruction and the decision from it.
PART_SUFFIX = "-part"
# The claim range (``TeacherConfig.goal_claim_range_m``): the goal is claimed in view only within
# that distance; beyond it the claim is "not" and the goal's place follows ("The goal is not close
# yet: the beige chair is 4.5 m ahead to the left"). Why: with the simulator's 6 m view range, 29%
# of the claims "in" are of a goal more than 3 m away, a few pixels of a 64 px frame, while the
# stop follows the claim only within 2 m. The version names the range ("template-v3-claim3m").


def _rng(key: str) -> random.Random:
    return random.Random(int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "big"))


def _direction(bearing_deg: float) -> str:
    b = bearing_deg
    if abs(b) <= 10:
        return "straight ahead"
    side = "left" if b > 0 else "right"
    if abs(b) <= 35:
        return f"ahead to the {side}"
    if abs(b) <= 100:
        return f"on my {side}"
    return f"behind me to the {side}"


def _obj(o: dict[str, Any]) -> str:
    color = f"{o['color']} " if o.get("color") else ""
    return f"the {color}{o['category']} {o['distance_m']:g} m {_direction(o['bearing_deg'])}"


def _goal_name(f: dict[str, Any]) -> str:
    """The goal object's colour and category ("beige chair") from ``facts["goal"]`` ("the beige
    chair in the living room"); "" when the trajectory has no goal object."""
    return _norm(f.get("goal") or "").removeprefix("the ").split(" in the ")[0]


def _goal_sentence(rng: random.Random, targets: list[str], instruction: str, goal: str = "", target: str = "") -> str:
    """``goal``: the goal's colour and category, said instead of the last target's bare category
    when that category is the goal's (the goal-check layout). ``target``: the phase's target with
    its colours (``facts["goal_target"]``, data.requests.g1_phase_goals), said instead."""
    if not (target or targets):
        short = instruction.strip().rstrip(".")
        return rng.choice([f'The instruction is: "{short}".', f'I am carrying out "{short}".'])
    if target:
        t, via = target.removeprefix("the "), ""
    else:
        t = targets[-1]
        if goal and _norm(goal).endswith(_norm(t)):
            t = goal
        via = f" by way of the {targets[0]}" if len(targets) > 1 and targets[0] != t else ""
    return rng.choice([
        f"The instruction asks me to get to the {t}{via}.",
        f"My target is the {t}{via}, as the instruction says.",
        f"Following the instruction, I am heading for the {t}{via}.",
    ])


def _norm(name: str) -> str:
    return name.replace("_", " ").strip().lower()


def _goal_in_view(rng: random.Random, targets: list[str], f: dict[str, Any], claim_range_m: float | None = None) -> str:
    """Whether the goal object is among the objects in view: the trajectory's goal object
    (``facts["goal"]``, e.g. "the green stool in the office") or else the instruction's last
    named landmark. With ``claim_range_m`` the goal is claimed in view only that close; farther,
    the claim is "not" and the goal's place follows it ("The goal is not close yet: the green
    stool is 4.5 m ahead to the left.")."""
    if _goal_name(f):
        seen = _goal_objects(f)
    elif targets:
        name = _norm(targets[-1])
        seen = [o for o in f.get("objects", []) if _norm(o["category"]) == name]
    else:
        return ""
    if not seen:
        return rng.choice(["The goal is not in view yet.", "The goal is not in sight yet."])
    o = min(seen, key=lambda o: o["distance_m"])
    color = f"{o['color']} " if o.get("color") else ""
    where = f"{o['distance_m']:g} m {_direction(o['bearing_deg'])}"
    cat = _norm(o["category"])
    if claim_range_m is not None and o["distance_m"] > claim_range_m:
        return rng.choice([f"The goal is not close yet: the {color}{cat} is {where}.",
                           f"The goal is not near yet: the {color}{cat} is {where}."])
    return rng.choice([f"The goal is in view: the {color}{cat}, {where}.", f"The goal is in sight: the {color}{cat}, {where}."])


def _goal_objects(f: dict[str, Any]) -> list[dict[str, Any]]:
    """The objects in view that are the goal object (``facts["goal"]``), nearest first."""
    name = _goal_name(f)
    if not name:
        return []
    return [o for o in f.get("objects", []) if _norm(f"{o.get('color') or ''} {o['category']}") == name or _norm(o["category"]) == name]


def _listed_objects(f: dict[str, Any], n: int = 3) -> list[dict[str, Any]]:
    """The ``n`` nearest objects in view, the nearest goal object among them when one is in view."""
    shown = f.get("objects", [])[:n]
    goal = _goal_objects(f)
    if goal and not any(o is goal[0] for o in shown):
        shown = [*shown[: n - 1], goal[0]]
    return shown


def _where(rng: random.Random, f: dict[str, Any]) -> str:
    parts = []
    if f.get("room"):
        parts.append(rng.choice([f"I am in the {f['room']}", f"I am currently in the {f['room']}"]))
    if f.get("progress") is not None:
        pct = round(100 * float(f["progress"]))
        parts.append(rng.choice([f"about {pct}% of the route is behind me", f"I have covered roughly {pct}% of the path"]))
    if f.get("distance_to_goal_m") is not None:
        parts.append(f"the goal is {f['distance_to_goal_m']:g} m away")
    if not parts:
        return ""
    s = ", ".join(parts)
    return s[0].upper() + s[1:] + "."


def _seen(rng: random.Random, objects: list[dict[str, Any]]) -> str:
    if not objects:
        return rng.choice(["No labelled object is in view right now.", "Nothing notable is in view."])
    names = [_obj(o) for o in objects[:3]]
    listed = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]
    return rng.choice([f"I can see {listed}.", f"In view: {listed}.", f"The camera shows {listed}."])


def _clearance(rng: random.Random, f: dict[str, Any]) -> str:
    d = f.get("obstacle_ahead_m")
    out = []
    if d is not None:
        if d < 0.6:
            out.append(rng.choice([f"An obstacle is only {d:g} m in front of me.", f"Something blocks the way {d:g} m ahead."]))
        else:
            out.append(rng.choice([f"The way ahead is clear for {d:g} m.", f"There is {d:g} m of free space in front."]))
    if f.get("next_turn") and f.get("next_turn_distance_m") is not None:
        out.append(rng.choice([
            f"The route bends {f['next_turn']} in {f['next_turn_distance_m']:g} m.",
            f"The path has its next bend, to the {f['next_turn']}, {f['next_turn_distance_m']:g} m on.",
        ]))
    return " ".join(out)


_BEHAVIOR_PHRASES = {
    "crawl": "lower my body and crawl under it",
    "unload": "unload what I carry",
    "reach": "reach toward the object",
    "grasp": "grasp the object",
    "lift": "lift the object",
    "transport": "carry the object toward its destination",
    "place": "place the object down",
    "stand": "stand still and steady",
    "sit": "sit down",
}


def _decision(rng: random.Random, a: dict[str, Any]) -> str:
    vx, vy, w, beh = a["vx"], a["vy"], a["omega"], a["behavior"]
    if beh == "stop" or (beh == "locomotion" and abs(vx) < 0.03 and abs(vy) < 0.03 and abs(w) < 0.03):
        return rng.choice(["I have reached the goal, so I stop.", "I am at the goal, so I stop here."])
    if beh in _BEHAVIOR_PHRASES:
        return f"So I {_BEHAVIOR_PHRASES[beh]}."
    side = "left" if w > 0 else "right"
    if abs(vx) < 0.05 and abs(w) >= 0.05:
        return rng.choice([f"So I rotate in place to the {side}.", f"So I turn {side} on the spot."])
    if vx >= 0.05 and abs(w) >= 0.15:
        return rng.choice([f"So I walk forward while turning {side}.", f"So I keep moving and curve to the {side}."])
    if vx >= 0.05:
        return rng.choice([f"So I move forward at {vx:g} m/s.", f"So I go straight ahead at {vx:g} m/s."])
    if vx <= -0.05:
        return "So I back up slowly."
    return f"So I sidestep to the {'left' if vy > 0 else 'right'}."


class TemplateTeacher:
    """Offline teacher; deterministic; grounded only in the request's labelled facts."""

    name = "template"
    concurrency = 1

    def __init__(self, goal_check: bool = False, goal_claim_range_m: float | None = None, instruction_part: bool = False):
        check_goal_claim_range(goal_claim_range_m, "goal_claim_range_m")
        self.goal_check = goal_check  # the goal-check layout (GOAL_CHECK_VERSION)
        self.claim_range_m = goal_claim_range_m  # the goal is claimed in view only this close (None: wherever seen)
        self.instruction_part = instruction_part  # open with the instruction's current sentence (PART_SUFFIX)
        self.version = (GOAL_CHECK_VERSION if goal_check else TEMPLATE_VERSION) + (
            f"-claim{goal_claim_range_m:g}m" if goal_claim_range_m is not None else "") + (PART_SUFFIX if instruction_part else "")

    def annotate(self, request) -> TeacherReply:
        rng = _rng(request.id)
        f = request.facts
        g = request.granularity
        if g == "episode":
            reasoning = self._episode(rng, request)
        elif self.goal_check:
            parts = [_goal_sentence(rng, request.targets, request.instruction, _goal_name(f), f.get("goal_target", "")), _where(rng, f),
                     _seen(rng, _listed_objects(f)), _goal_in_view(rng, request.targets, f, self.claim_range_m), _clearance(rng, f)]
        else:
            parts = [_goal_sentence(rng, request.targets, request.instruction, target=f.get("goal_target", "")), _goal_in_view(rng, request.targets, f, self.claim_range_m),
                     _where(rng, f), _seen(rng, f.get("objects", [])), _clearance(rng, f)]
        if g != "episode":
            if self.instruction_part:
                part = f.get("instruction_part")
                if not part:
                    raise ValueError(f"{request.id}: the instruction-part layout needs the fact instruction_part "
                                     "(DataConfig.instruction_parts has no parts for this episode)")
                parts.insert(0, PART_PREFIX + part_phrase(part))
            if g == "step":
                parts.append(_decision(rng, f["action"]))
            else:
                cmd = f["nav_command"]
                parts.append(rng.choice([f"So the next decision is to {cmd}.", f"Therefore I {cmd}.", f"The next move is: {cmd}."])
                             if cmd != "stop" else rng.choice(["The goal is here, so I stop.", "I have arrived, so the decision is to stop."]))
            reasoning = " ".join(p for p in parts if p)
        return TeacherReply(format_output(reasoning, request.expert_answer), {"teacher": self.name, "version": self.version})

    def _episode(self, rng: random.Random, request) -> str:
        f = request.facts
        parts = [_goal_sentence(rng, request.targets, request.instruction)]
        d = f.get("final_distance_to_goal_m")
        where = f" {d:g} m from the goal" if d is not None else ""
        if f.get("success"):
            parts.append(rng.choice([f"The episode succeeded after {f['steps']} steps, ending{where}.", f"Outcome: success in {f['steps']} steps, stopping{where}."]))
        else:
            parts.append(rng.choice([f"The episode failed after {f['steps']} steps, ending{where}.", f"Outcome: failure after {f['steps']} steps, ending{where}."]))
        if f.get("rooms"):
            parts.append("The route passed through the " + " then the ".join(f["rooms"]) + ".")
        sal = f.get("salient_objects") or []
        if sal:
            names = [f"the {o.get('color', '') + ' ' if o.get('color') else ''}{o['category']}" for o in sal[:3]]
            parts.append(rng.choice(["Salient landmarks were ", "The most useful landmarks were "]) + ", ".join(names) + ".")
        strat = []
        if f.get("forward_m"):
            strat.append(f"walk about {f['forward_m']:g} m in total")
        if f.get("turns"):
            strat.append("turn " + ", ".join(t.replace(" ", " by ") + " degrees" for t in f["turns"][:4]))
        if f.get("behaviors"):
            strat.append("use the " + ", ".join(f["behaviors"]) + " skill(s)")
        if strat:
            parts.append(rng.choice(["The strategy was to ", "The executed plan was to "]) + "; ".join(strat) + ".")
        return " ".join(parts)

