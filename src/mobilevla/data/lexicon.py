"""Words the data engine recognises in instructions and reasoning: object categories and rooms.

Used on both sides: the template teacher names the instruction's targets, and the relevance
and hallucination checks find which objects a text mentions. Matching is on whole words,
singular or plural, case-insensitive; multi-word names ("coffee table") win over their parts.
"""

from __future__ import annotations

import re
from typing import Iterable

# Household categories a teacher may name (the simulator's categories are added at run time).
OBJECT_CATEGORIES: tuple[str, ...] = (
    "armchair", "bathtub", "bed", "bench", "bookshelf", "box", "cabinet", "chair", "clock",
    "coffee table", "couch", "counter", "cupboard", "curtain", "desk", "dishwasher", "door",
    "dresser", "fireplace", "fridge", "lamp", "microwave", "mirror", "nightstand", "ottoman",
    "oven", "painting", "piano", "plant", "refrigerator", "rug", "shelf", "shower", "sink",
    "sofa", "stairs", "stool", "stove", "table", "television", "toilet", "towel", "tv",
    "vase", "wardrobe", "washing machine", "window", "ball", "tray", "bar", "gate", "cone",
    "cup", "bottle", "bowl", "basket", "trash can", "cube",
)
ROOM_TYPES: tuple[str, ...] = (
    "bathroom", "bedroom", "corridor", "dining room", "hallway", "kitchen", "living room",
    "office", "laundry room", "study", "garage", "lobby", "closet", "entryway",
)
# Words that look like objects but are structure or free space; never counted as hallucinated.
STRUCTURE_WORDS: frozenset[str] = frozenset({"wall", "floor", "ceiling", "doorway", "room", "path", "corner", "goal", "target"})


def _plural(word: str) -> str:
    if word.endswith(("s", "x", "ch", "sh")):
        return word + "es"
    if word.endswith("f"):
        return word[:-1] + "ves"
    if word.endswith("y") and word[-2:-1] not in "aeiou":
        return word[:-1] + "ies"
    return word + "s"


def _pattern(names: Iterable[str]) -> re.Pattern[str]:
    forms: dict[str, str] = {}
    for n in names:
        n = n.strip().lower()
        if not n:
            continue
        last = n.split(" ")[-1]
        forms[n] = n
        forms[n[: len(n) - len(last)] + _plural(last)] = n
    alts = sorted(forms, key=len, reverse=True)
    body = "|".join(re.escape(a).replace(r"\ ", r"[\s_-]+") for a in alts)
    return re.compile(rf"(?<![a-z])({body})(?![a-z])", re.IGNORECASE), forms  # type: ignore[return-value]


class Lexicon:
    """A set of object categories and room names with a whole-word matcher."""

    def __init__(self, objects: Iterable[str] = OBJECT_CATEGORIES, rooms: Iterable[str] = ROOM_TYPES):
        self.objects = frozenset(o.strip().lower().replace("_", " ") for o in objects if o.strip())
        self.rooms = frozenset(r.strip().lower().replace("_", " ") for r in rooms if r.strip())
        self._re, self._forms = _pattern(self.objects | self.rooms)

    def extended(self, objects: Iterable[str] = (), rooms: Iterable[str] = ()) -> "Lexicon":
        return Lexicon(self.objects | {o.lower().replace("_", " ") for o in objects}, self.rooms | {r.lower().replace("_", " ") for r in rooms})

    def _names(self, text: str) -> list[str]:
        """Every canonical name in ``text``, in order, with repeats."""
        out = []
        for m in self._re.finditer(text or ""):
            form = re.sub(r"[\s_-]+", " ", m.group(1).lower())
            out.append(self._forms.get(form, form))
        return out

    def mentions(self, text: str) -> list[str]:
        """Canonical names mentioned in ``text``, in order of first mention, without repeats."""
        return list(dict.fromkeys(self._names(text)))

    def targets(self, text: str) -> list[str]:
        """``mentions(text)`` with the name mentioned *last* moved to the end: the goal of "...
        past the gray chair ... past the black nightstand. Stop next to the pink chair." is the
        chair, which ``mentions`` lists first (it was mentioned first)."""
        every = self._names(text)
        names = list(dict.fromkeys(every))
        if names and names[-1] != every[-1]:
            names = [n for n in names if n != every[-1]] + [every[-1]]
        return names

    def object_mentions(self, text: str) -> list[str]:
        return [m for m in self.mentions(text) if m in self.objects and m not in STRUCTURE_WORDS]

    def room_mentions(self, text: str) -> list[str]:
        return [m for m in self.mentions(text) if m in self.rooms]


# Synonyms treated as the same object when checking for hallucinations.
SYNONYMS: dict[str, str] = {"couch": "sofa", "fridge": "refrigerator", "tv": "television", "cupboard": "cabinet"}


def canonical(name: str) -> str:
    name = name.lower().replace("_", " ").strip()
    return SYNONYMS.get(name, name)
