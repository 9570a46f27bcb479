"""Navigation instructions generated from a reference path and a scene's semantic map, and a
checker that reads an instruction back against the scene.

Two styles:

* ``r2r``: short (about 30 words), the turns and a landmark at each, e.g. "Walk forward past
  the red chair. Turn left at the blue sofa and go into the kitchen. Stop next to the white table."
* ``rxr``: longer (80 words or more), the start room and what is around, each leg with its
  length and the landmarks passed on the left or right, each turn with its landmark, and the
  goal with two landmarks.

Every landmark is named ``<color> <category>`` and is an object of the scene; a landmark at a
turn lies within ``TURN_LANDMARK_M`` of the turn; a landmark passed on a side lies within
``PASS_LANDMARK_M`` of the leg on that side; the goal landmark within ``GOAL_LANDMARK_M`` of
the goal. ``check_instruction`` re-derives all of this from the text alone (it does not see
the generator's choices) and returns the list of violations.
"""

from __future__ import annotations

import math
import random
import re
from dataclasses import dataclass, field
from typing import Any, Sequence

from .pathgeom import Leg, Turn, analyse, distance_to_leg, side_of

TURN_LANDMARK_M = 2.0
PASS_LANDMARK_M = 1.8
GOAL_LANDMARK_M = 2.0
TURN_DONE_M = 0.5  # a turn's sentence is carried out this far into the leg after it
WALK_DONE_M = 1.0  # a walk's sentence this far before its leg ends (the turn's sentence takes over)
GOAL_PART_M = 3.0  # the goal's sentence takes over this far from the end of the route


@dataclass(frozen=True)
class MapObject:
    object_id: str
    category: str  # e.g. "chair", "potted plant" (lower case)
    color: str  # e.g. "red"
    xy: tuple[float, float]
    room: str = ""  # room id


@dataclass(frozen=True)
class MapRoom:
    room_id: str
    type: str  # e.g. "kitchen", "living room"
    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax

    def contains(self, xy: Sequence[float]) -> bool:
        x0, y0, x1, y1 = self.bounds
        return x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1


@dataclass
class SceneMap:
    """What instructions may talk about: rooms (axis-aligned boxes) and objects."""

    rooms: list[MapRoom]
    objects: list[MapObject]
    categories: tuple[str, ...] = ()  # the whole vocabulary (defaults to the scene's own)
    colors: tuple[str, ...] = ()
    room_types: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.categories = tuple(self.categories) or tuple(sorted({o.category for o in self.objects}))
        self.colors = tuple(self.colors) or tuple(sorted({o.color for o in self.objects}))
        self.room_types = tuple(self.room_types) or tuple(sorted({r.type for r in self.rooms}))

    def room_at(self, xy: Sequence[float]) -> MapRoom | None:
        for r in self.rooms:
            if r.contains(xy):
                return r
        return None


def _name(o: MapObject) -> str:
    return f"{o.color} {o.category}"


@dataclass
class Instruction:
    text: str
    style: str
    landmarks: list[str] = field(default_factory=list)  # object ids named, in order
    goal_landmark: str | None = None  # the object id the goal is "next to", if the text names one
    # each sentence with the metres of route still ahead once it is carried out (``current_part``):
    # a turn half a metre into the leg after it, a walk a metre before its leg ends (3 m on the
    # last leg), at most half-way along a short leg; the goal's sentences at the goal (0)
    parts: list[tuple[str, float]] = field(default_factory=list)

    @property
    def words(self) -> int:
        return len(self.text.split())


# --------------------------------------------------------------------------------------
# Generation
# --------------------------------------------------------------------------------------


def _unique_objects(smap: SceneMap) -> list[MapObject]:
    """Objects whose "<color> <category>" name is unique in the scene (so a name is a referent)."""
    names: dict[str, int] = {}
    for o in smap.objects:
        names[_name(o)] = names.get(_name(o), 0) + 1
    return [o for o in smap.objects if names[_name(o)] == 1]


def _nearest(objs: Sequence[MapObject], xy: Sequence[float], radius: float, exclude=()) -> MapObject | None:
    best, bd = None, radius
    for o in objs:
        if o.object_id in exclude:
            continue
        d = math.dist(o.xy, xy[:2])
        if d <= bd:
            best, bd = o, d
    return best


def _passed(objs: Sequence[MapObject], leg: Leg, exclude=()) -> list[MapObject]:
    out = []
    for o in objs:
        if o.object_id in exclude:
            continue
        d, t = distance_to_leg(leg, o.xy)
        if d <= PASS_LANDMARK_M and 0.15 < t < 0.85:
            out.append((t, o))
    return [o for _, o in sorted(out, key=lambda p: p[0])]


def _rooms_along(smap: SceneMap, leg: Leg) -> list[MapRoom]:
    seen: list[MapRoom] = []
    n = max(2, int(leg.length / 0.25))
    for k in range(n + 1):
        t = k / n
        p = (leg.start[0] + t * (leg.end[0] - leg.start[0]), leg.start[1] + t * (leg.end[1] - leg.start[1]))
        r = smap.room_at(p)
        if r is not None and (not seen or seen[-1].room_id != r.room_id):
            seen.append(r)
    return seen


def _turn_phrase(t: Turn) -> str:
    return "turn around" if t.direction == "around" else f"turn {t.direction}"


def generate_instruction(
    smap: SceneMap,
    path_xy: Sequence[Sequence[float]],
    start_yaw: float,
    style: str = "r2r",
    seed: int = 0,
) -> Instruction:
    """An instruction that is true of ``smap`` for the reference path ``path_xy`` (sim frame)."""
    if style not in ("r2r", "rxr"):
        raise ValueError(f"instruction style must be r2r or rxr, got {style!r}")
    rng = random.Random(seed)
    legs, turns = analyse(path_xy, start_yaw)
    objs = _unique_objects(smap)
    goal = tuple(map(float, path_xy[-1][:2]))
    used: list[str] = []
    sentences: list[str] = []
    until: list[float] = []  # per sentence: the metres along the route at which it is carried out
    total = sum(leg.length for leg in legs)
    starts = [sum(leg.length for leg in legs[:i]) for i in range(len(legs))]
    turn_at = {t.index: t for t in turns}

    def walk_done(i: int) -> float:  # where leg i's walk sentence is carried out (metres along the route)
        last = GOAL_PART_M if i == len(legs) - 1 else WALK_DONE_M
        return starts[i] + max(legs[i].length / 2, legs[i].length - last)
    goal_room = smap.room_at(goal)
    start_room = smap.room_at(path_xy[0])

    if style == "rxr" and start_room is not None:
        first_passed = {o.object_id for o in _passed(objs, legs[0])} if legs else set()
        near = _nearest(objs, path_xy[0], 3.0, exclude=first_passed)
        s = f"You are starting in the {start_room.type}"
        if near is not None:
            rel = _relative(near.xy, path_xy[0], start_yaw)
            s += f", with the {_name(near)} {rel}"
            used.append(near.object_id)
        sentences.append(s + ".")
        until.append(0.0)  # carried out before the first step

    for i, leg in enumerate(legs):
        t = turn_at.get(i)
        if t is not None:
            lm = _nearest(objs, t.xy, TURN_LANDMARK_M, exclude=used)
            if style == "r2r":
                s = _turn_phrase(t).capitalize()
                if lm is not None:
                    s += f" at the {_name(lm)}"
                    used.append(lm.object_id)
            else:
                if lm is not None:
                    opener = rng.choice(("When you reach the", "Once you get to the", "At the"))
                    s = f"{opener} {_name(lm)}, {_turn_phrase(t)}"
                    used.append(lm.object_id)
                else:
                    s = rng.choice(("Then", "Now", "Here")) + f" {_turn_phrase(t)}"
            sentences.append(s + ".")
            until.append(starts[i] + min(TURN_DONE_M, leg.length / 2))
        passed = _passed(objs, leg, exclude=used)
        rooms = _rooms_along(smap, leg)
        new_room = rooms[-1] if len(rooms) > 1 else None
        if style == "r2r":
            verb = "Walk forward" if i == 0 else rng.choice(("Continue straight", "Go straight", "Walk ahead"))
            s = verb
            if passed:
                s += f" past the {_name(passed[0])}"
                used.append(passed[0].object_id)
            if new_room is not None and i < len(legs) - 1:
                s += f" and go into the {new_room.type}"
            if s != verb or i == 0:
                sentences.append(s + ".")
                until.append(walk_done(i))
        else:
            metres = max(1, int(round(leg.length)))
            verb = "Walk forward" if i == 0 else rng.choice(("Keep walking straight", "Continue forward", "Go straight ahead"))
            s = f"{verb} about {metres} {'meter' if metres == 1 else 'meters'}"
            for j, o in enumerate(passed[:2]):
                s += f", {'passing' if j == 0 else 'then passing'} the {_name(o)} on your {side_of(leg, o.xy)}"
                used.append(o.object_id)
            if new_room is not None:
                s += f", and go from the {rooms[0].type} into the {new_room.type}"
            sentences.append(s + ".")
            until.append(walk_done(i))

    end_lm = _nearest(objs, goal, GOAL_LANDMARK_M, exclude=used) or _nearest(objs, goal, GOAL_LANDMARK_M)
    if style == "r2r":
        if end_lm is not None:
            sentences.append(f"Stop next to the {_name(end_lm)}.")
            used.append(end_lm.object_id)
        elif goal_room is not None:
            sentences.append(f"Stop in the {goal_room.type}.")
        else:
            sentences.append("Stop there.")
    else:
        s = "Your goal is"
        if goal_room is not None:
            s += f" in the {goal_room.type}"
        if end_lm is not None:
            s += f", right next to the {_name(end_lm)}"
            used.append(end_lm.object_id)
        sentences.append(s + ".")
        same_room = goal_room.room_id if goal_room is not None else None
        others = [o for o in objs if o.object_id not in used and math.dist(o.xy, goal) <= 3.5
                  and same_room is not None and smap.room_at(o.xy) is goal_room]
        lines = ("In the same room you will also notice the {}.", "There is a {} nearby as well.")
        for j, o in enumerate(others[:2]):
            sentences.append(lines[j].format(_name(o)))
            used.append(o.object_id)
        sentences.append("Stop once you are standing there, that is the end of the route.")
    until += [total] * (len(sentences) - len(until))  # the goal's sentences: carried out at the goal
    return Instruction(" ".join(sentences), style, used, end_lm.object_id if end_lm is not None else None,
                       parts=[(t, max(0.0, total - u)) for t, u in zip(sentences, until)])


def current_part(parts: Sequence[Sequence[Any]], remaining_m: float, at_goal: bool = False) -> str | None:
    """The sentence of ``parts`` (``Instruction.parts``: ``(sentence, metres left once carried
    out)``) being carried out ``remaining_m`` from the goal along the route: the first one not yet
    carried out; ``at_goal`` (the stop): the last one. None without parts."""
    if not parts:
        return None
    if not at_goal:
        for text, left_m in parts:
            if float(remaining_m) > float(left_m):
                return str(text)
    return str(parts[-1][0])


def _relative(obj_xy, at_xy, yaw) -> str:
    b = math.atan2(obj_xy[1] - at_xy[1], obj_xy[0] - at_xy[0]) - yaw
    b = math.degrees(math.atan2(math.sin(b), math.cos(b)))
    if abs(b) <= 45:
        return "in front of you"
    if abs(b) >= 135:
        return "behind you"
    return "on your left" if b > 0 else "on your right"


# --------------------------------------------------------------------------------------
# Checking an instruction against the scene and the path (reads the text only)
# --------------------------------------------------------------------------------------


def check_instruction(text: str, smap: SceneMap, path_xy: Sequence[Sequence[float]], start_yaw: float) -> list[str]:
    """Violations of ``text`` against the scene and path (an empty list: the instruction is true).

    Checked: every ``<color> <category>`` phrase names an object of the scene; room types named
    are rooms the path passes through; the turns said, in order, are the path's turns; a
    landmark in a turn sentence is within ``TURN_LANDMARK_M`` of that turn; "passing the X on
    your left/right" is on that side of the current leg; the "next to the X" landmark is near
    the goal.
    """
    problems: list[str] = []
    legs, turns = analyse(path_xy, start_yaw)
    goal = tuple(map(float, path_xy[-1][:2]))
    cats = sorted(smap.categories, key=len, reverse=True)
    phrase = re.compile(
        r"\b(" + "|".join(map(re.escape, smap.colors)) + r") (" + "|".join(map(re.escape, cats)) + r")\b"
    )
    path_rooms = {r.type for leg in legs for r in _rooms_along(smap, leg)}
    if (r := smap.room_at(path_xy[0])) is not None:
        path_rooms.add(r.type)
    by_name: dict[str, list[MapObject]] = {}
    for o in smap.objects:
        by_name.setdefault(_name(o), []).append(o)

    said_turns = []
    turn_k = 0
    leg_k = 0
    for sent in re.split(r"(?<=\.)\s+", text.strip()):
        low = sent.lower()
        names = [f"{m.group(1)} {m.group(2)}" for m in phrase.finditer(low)]
        for n in names:
            if n not in by_name:
                problems.append(f"names a {n!r} but the scene has none")
        for rt in smap.room_types:
            if re.search(rf"\b{re.escape(rt)}\b", low) and rt not in path_rooms:
                problems.append(f"names the room {rt!r} but the path does not pass through one")
        m = re.search(r"\bturn (left|right|around)\b", low)
        if m:
            said_turns.append(m.group(1))
            if turn_k < len(turns):
                t = turns[turn_k]
                for n in names:
                    if n in by_name and min(math.dist(o.xy, t.xy) for o in by_name[n]) > TURN_LANDMARK_M + 1e-6:
                        problems.append(f"says to turn at the {n} but it is not within {TURN_LANDMARK_M} m of turn {turn_k + 1}")
                leg_k = t.index
            turn_k += 1
        for pm in re.finditer(r"passing the ([a-z ]+?) on your (left|right)", low):
            n, side = pm.group(1), pm.group(2)
            if n in by_name and leg_k < len(legs):
                leg = legs[leg_k]
                ok = any(
                    side_of(leg, o.xy) == side and distance_to_leg(leg, o.xy)[0] <= PASS_LANDMARK_M + 1e-6
                    for o in by_name[n]
                )
                if not ok:
                    problems.append(f"says the {n} is passed on the {side} of leg {leg_k + 1}, it is not")
        nm = re.search(r"next to the ([a-z ]+?)(?:[.,]|$)", low)
        if nm and nm.group(1) in by_name:
            if min(math.dist(o.xy, goal) for o in by_name[nm.group(1)]) > GOAL_LANDMARK_M + 1e-6:
                problems.append(f"says the goal is next to the {nm.group(1)}, it is farther than {GOAL_LANDMARK_M} m")
    path_turns = [t.direction for t in turns]
    if said_turns != path_turns:
        problems.append(f"turns said {said_turns} but the path turns {path_turns}")
    return problems


# --------------------------------------------------------------------------------------
# From the simulator's scene
# --------------------------------------------------------------------------------------

LANDMARK_KINDS = ("furniture", "obstacle")


def words(name: str) -> str:
    """``coffee_table`` -> ``coffee table`` (how names are written in instructions)."""
    return name.replace("_", " ")


def scene_map_from_semantic(sem: dict, categories: Sequence[str] = (), colors: Sequence[str] = (),
                            room_types: Sequence[str] = ()) -> SceneMap:
    """A ``SceneMap`` from ``Scene.semantic_map()``: rooms, and furniture/obstacles as landmarks
    (small objects on surfaces and low bars are not used as landmarks)."""
    rooms = [MapRoom(r["room_id"], words(r["type"]), tuple(map(float, r["bounds"]))) for r in sem["rooms"]]
    objs = [
        MapObject(o["object_id"], words(o["category"]), o["color"], (float(o["position"][0]), float(o["position"][1])), o.get("room_id", ""))
        for o in sem["objects"]
        if o.get("kind") in LANDMARK_KINDS
    ]
    return SceneMap(rooms, objs, tuple(words(c) for c in categories), tuple(colors), tuple(words(t) for t in room_types))


def scene_map(scene) -> SceneMap:
    """The ``SceneMap`` of a ``mobilevla.sim.scenes.Scene`` with the simulator's whole vocabulary
    (so the checker recognises any category or colour, not only the scene's own)."""
    from ..sim import scenes as S

    cats = list(S.CATALOG) + list(S.OBSTACLES) + list(S.SMALL_OBJECTS) + ["bar"]
    return scene_map_from_semantic(scene.semantic_map(), cats, list(S.COLORS), list(S.ROOM_TYPES))
