"""The simulator's object list: a privileged stand-in for what the camera shows.

A diagnosis variant of the policy (``model.perception=object_list``) reads, instead of its RGB
frames, the list of objects the simulator knows to be in view, written into the prompt as one
line. Its canonical form, stored in a record as ``observation.objects`` (an extension of the
authors' schema, which their reader never sees) and built in closed loop from the simulator's
step ``info``::

    {"room": "kitchen",                                   # the room the robot is in (or null)
     "in_view": [{"category": "sink", "color": "white",   # nearest first, at most 6
                  "bearing_deg": 20, "distance_m": 1.2}]}  # + is to the left; metres from the base

The data engine (``data.requests``), the evaluation's checkpoint policy and closed-loop GRPO
build it with ``object_list`` from the same fields (``sim.env.objects_in_view``'s dicts or the
recorded ``ObjectInView``), so training and closed loop read the same text
(``object_list_text``). A robot has no such list: a policy that needs one cannot be deployed.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping

from .output import type_name

PERCEPTIONS = ("sensors", "object_list")  # model.perception: what the policy reads (object_list: this list)
MAX_OBJECTS = 6  # as many as a step rationale names (data.requests._label_facts)
EXTRAS_KEY = "object_list"  # where an Observation carries it (Observation.extras)


def _get(o: Any, k: str) -> Any:
    return o.get(k) if isinstance(o, Mapping) else getattr(o, k, None)


def object_list(objects_in_view: Iterable[Any] | None, room: str | None) -> dict[str, Any]:
    """The canonical object list from the simulator's objects in view (dicts or
    ``ObjectInView``: category, color, bearing_rad, distance_m) and the robot's room."""
    objs = sorted(objects_in_view or [], key=lambda o: float(_get(o, "distance_m")))
    return {
        "room": room if room else None,
        "in_view": [
            {"category": str(_get(o, "category")), "color": _get(o, "color") or None,
             "bearing_deg": int(round(math.degrees(float(_get(o, "bearing_rad"))))),
             "distance_m": round(float(_get(o, "distance_m")), 1) + 0.0}
            for o in objs[:MAX_OBJECTS]
        ],
    }


def sim_extras(info: Mapping[str, Any] | None, extras: dict[str, Any] | None = None) -> dict[str, Any]:
    """An ``Observation``'s ``extras`` with the object list of the simulator's step ``info``
    (``objects_in_view``, ``room``) under ``"object_list"``, when the info has one."""
    out = dict(extras or {})
    if info is not None and "objects_in_view" in info:
        out[EXTRAS_KEY] = object_list(info["objects_in_view"], info.get("room"))
    return out


def _side(bearing_deg: int) -> str:
    if abs(bearing_deg) < 10:
        return "ahead"
    return f"{abs(bearing_deg)} deg {'left' if bearing_deg > 0 else 'right'}"


def object_list_text(objects: Mapping[str, Any]) -> str:
    """The prompt line of an object list, e.g. ``Seen: in the kitchen; white sink 1.2 m 20 deg
    left; gray sofa 3.4 m ahead``; ``Seen: nothing`` when no object is in view."""
    parts = [f"in the {objects['room']}"] if objects.get("room") else []
    for o in objects.get("in_view") or []:
        name = f"{o['color']} {o['category']}" if o.get("color") else str(o["category"])
        parts.append(f"{name} {float(o['distance_m']):.1f} m {_side(int(o['bearing_deg']))}")
    return "Seen: " + ("; ".join(parts) if parts else "nothing") + "\n"


def check_object_list(v: Any, field: str = "observation.objects") -> list[tuple[str, str]]:
    """Problems of a stored object list, as ``(field, message)`` pairs (empty when valid)."""
    if not isinstance(v, dict):
        return [(field, f"must be an object, got {type_name(v)}")]
    out: list[tuple[str, str]] = []
    extra = sorted(set(v) - {"room", "in_view"})
    if extra:
        out.append((field, f"unknown keys {extra} (expected 'room' and 'in_view')"))
    if v.get("room") is not None and not isinstance(v.get("room"), str):
        out.append((f"{field}.room", f"must be a string or null, got {type_name(v.get('room'))}"))
    items = v.get("in_view")
    if not isinstance(items, list):
        return out + [(f"{field}.in_view", f"must be a list, got {type_name(items)}")]
    for i, o in enumerate(items):
        f = f"{field}.in_view[{i}]"
        if not isinstance(o, dict):
            out.append((f, f"must be an object, got {type_name(o)}"))
            continue
        if not isinstance(o.get("category"), str) or not o.get("category"):
            out.append((f"{f}.category", "must be a non-empty string"))
        if o.get("color") is not None and not isinstance(o.get("color"), str):
            out.append((f"{f}.color", f"must be a string or null, got {type_name(o.get('color'))}"))
        for k in ("bearing_deg", "distance_m"):
            x = o.get(k)
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                out.append((f"{f}.{k}", f"must be a finite number, got {type_name(x)}"))
    return out


__all__ = ["PERCEPTIONS", "MAX_OBJECTS", "EXTRAS_KEY", "object_list", "sim_extras", "object_list_text", "check_object_list"]
