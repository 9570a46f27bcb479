"""Trajectories -> annotation requests, one per sample, at the three granularities.

* episode: the whole episode (outcome, salient observations, strategy); answer = the nav plan.
* step: one step's observation and state-action history; answer = ``(Vx, Vy, omega, behavior)``.
* nav: the long-horizon decision at the start of a run of identical nav primitives; answer =
  the merged command in the strict grammar (``move forward 75 cm``).

``plan_requests`` picks samples so the granularity counts follow the configured mix exactly
(the largest set the trajectories allow), seeded and independent of run order, so a rerun
plans the same ids. Only train-split trajectories are accepted (``SplitError`` otherwise).
"""

from __future__ import annotations

import hashlib
import json
import math
import random
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable

from ..history import frame_steps, trajectory_history
from ..schema import object_list
from ..trajectory import Trajectory, frame_paths
from ..types import NavCommand
from .config import GRANULARITY_ORDER, DataConfig
from .lexicon import Lexicon, canonical


class SplitError(ValueError):
    """A trajectory from a validation or test split was given to the engine."""


@dataclass
class SourceTrajectory:
    """A trajectory folder and its loaded labels. ``key`` is unique in a dataset."""

    folder: Path
    traj: Trajectory
    key: str

    @classmethod
    def load(cls, folder: str | Path) -> "SourceTrajectory":
        folder = Path(folder)
        t = Trajectory.load(folder)
        resolve_semantic_map(t, folder)
        eid = t.episode_id
        key = _slug(eid if eid.startswith(f"{t.suite}-") else f"{t.suite}-{eid}")  # "quard-quard-go_to-..." -> "quard-go_to-..."
        return cls(folder, t, key)


SEMANTIC_MAP_FILE = "semantic_map.json"


def resolve_semantic_map(t: Trajectory, folder: str | Path) -> None:
    """Put the scene's objects into ``t.extras["semantic_map"]`` as ``[{category, color, room}]``.

    The simulator's expert writes the whole map (``Scene.semantic_map()``: rooms, doors, walls,
    objects) to ``semantic_map.json`` beside ``trajectory.json`` and stores the file name in
    ``extras["semantic_map"]``; importers may store the list itself. Both are accepted; the
    rooms of a whole map go to ``extras["rooms"]``. A named file that is missing or broken is an
    error (the hallucination check would otherwise run against an empty map).
    """
    sm = t.extras.get("semantic_map")
    if sm is None and (Path(folder) / SEMANTIC_MAP_FILE).exists():
        sm = SEMANTIC_MAP_FILE
    if isinstance(sm, str):
        p = Path(folder) / sm
        try:
            sm = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise ValueError(f"{folder}: extras.semantic_map: cannot read {p}: {e}") from None
    if isinstance(sm, dict):
        if isinstance(sm.get("rooms"), list) and not t.extras.get("rooms"):
            t.extras["rooms"] = [r.get("type", "") if isinstance(r, dict) else str(r) for r in sm["rooms"]]
        sm = sm.get("objects", [])
    if sm is None:
        return
    if not isinstance(sm, list):
        raise ValueError(f"{folder}: extras.semantic_map: expected a list of objects, a map or a file name, got {type(sm).__name__}")
    t.extras["semantic_map"] = [
        {"category": str(o["category"]), "color": str(o.get("color") or ""), "room": str(o.get("room") or "")}
        if isinstance(o, dict) and o.get("category") else o
        for o in sm if isinstance(o, (dict, str))
    ]


@dataclass
class AnnotationRequest:
    """Everything a teacher may see for one sample, plus what QC needs to judge the reply."""

    id: str
    granularity: str
    traj_key: str
    folder: str  # the trajectory folder (absolute)
    episode_id: str
    split: str
    embodiment: str
    suite: str
    scene_id: str
    instruction: str
    step_index: int | None
    history: list[dict[str, Any]]
    frames: dict[str, list[str]]  # modality -> paths relative to ``folder``; the last is current
    facts: dict[str, Any]  # what the simulator knows about this sample (grounding)
    expert_answer: str  # the expert's answer payload (step JSON, nav command, or plan)
    expert_action: dict[str, Any] | None = None
    scene_objects: list[str] = field(default_factory=list)
    scene_rooms: list[str] = field(default_factory=list)
    targets: list[str] = field(default_factory=list)  # the instruction's objects/rooms, the last-mentioned (the goal) last
    scene_colors: dict[str, list[str]] = field(default_factory=dict)  # category -> colours in the scene
    source: str = "sim-expert"
    objects: dict[str, Any] | None = None  # the simulator's object list (schema.objects), with data.object_list

    def frame_files(self) -> dict[str, list[Path]]:
        return {m: [Path(self.folder) / p for p in ps] for m, ps in self.frames.items()}

    def content_hash(self) -> str:
        """sha256 over the inputs a teacher sees (text fields and frame bytes)."""
        h = hashlib.sha256()
        for part in (self.granularity, self.instruction, repr(self.history), repr(sorted(self.facts.items())), self.expert_answer):
            h.update(part.encode("utf-8"))
            h.update(b"\0")
        for mod in sorted(self.frames):
            for p in self.frame_files()[mod]:
                h.update(mod.encode())
                h.update(p.read_bytes() if p.exists() else b"<missing>")
        return h.hexdigest()


def _slug(s: str) -> str:
    out = "".join(c if c.isalnum() or c in "-_." else "_" for c in s)
    return out.strip("_") or "traj"


def check_split(trajs: Iterable[SourceTrajectory]) -> None:
    """Refuse every trajectory not from the train split (Appendix B, data split integrity)."""
    bad = [f"{s.folder}: split {s.traj.split!r} (episode {s.traj.episode_id})" for s in trajs if s.traj.split != "train"]
    if bad:
        raise SplitError(
            "the data engine annotates training episodes only; refusing "
            f"{len(bad)} trajectory(ies) from other splits:\n  " + "\n  ".join(bad[:20])
        )


# --------------------------------------------------------------------------------------
# Per-trajectory facts
# --------------------------------------------------------------------------------------


def scene_vocabulary(t: Trajectory) -> tuple[list[str], list[str]]:
    """Object categories and rooms in the scene's semantic map (plus everything seen)."""
    objs: set[str] = set()
    rooms: set[str] = set()
    for key in ("semantic_map", "scene_objects"):
        items = t.extras.get(key, []) or []
        for o in items if isinstance(items, list) else []:  # a file name: see resolve_semantic_map
            if isinstance(o, str):
                objs.add(canonical(o))
            elif isinstance(o, dict):
                if o.get("category"):
                    objs.add(canonical(str(o["category"])))
                if o.get("room"):
                    rooms.add(str(o["room"]).lower().replace("_", " "))
    for r in t.extras.get("rooms", []) or []:
        rooms.add(str(r.get("type", r) if isinstance(r, dict) else r).lower().replace("_", " "))
    for s in t.steps:
        if s.room:
            rooms.add(s.room.lower().replace("_", " "))
        for o in s.objects_in_view:
            objs.add(canonical(o.category))
            if o.room:
                rooms.add(o.room.lower().replace("_", " "))
    return sorted(objs), sorted(rooms)


def scene_colors(t: Trajectory) -> dict[str, list[str]]:
    out: dict[str, set[str]] = {}
    items = [o for key in ("semantic_map", "scene_objects") if isinstance(t.extras.get(key), list)
             for o in t.extras[key] if isinstance(o, dict)]
    items += [{"category": o.category, "color": o.color} for s in t.steps for o in s.objects_in_view]
    for o in items:
        if o.get("category") and o.get("color"):
            out.setdefault(canonical(str(o["category"])), set()).add(str(o["color"]).lower())
    return {k: sorted(v) for k, v in sorted(out.items())}


def lexicon_for(objects: Iterable[str], rooms: Iterable[str]) -> Lexicon:
    return _lexicon_cached(tuple(sorted(objects)), tuple(sorted(rooms)))


@lru_cache(maxsize=256)
def _lexicon_cached(objects: tuple[str, ...], rooms: tuple[str, ...]) -> Lexicon:
    return _BASE_LEXICON.extended(objects, rooms)


_BASE_LEXICON = Lexicon()


def _r(x: float | None, n: int = 2) -> float | None:
    return None if x is None else round(float(x), n) + 0.0


# Step facts only the simulator knows: the route's progress, the geodesic distance to the goal and
# the next bend of the shortest path. With ``DataConfig.step_facts = "observable"`` (the default)
# they are withheld from the teacher, so that a step rationale explains the action from what the
# robot perceives and remembers (the paper's definition of step-level reasoning); a model that is
# taught to state them has to hallucinate them at test time.
PRIVILEGED_STEP_FACTS = ("progress", "distance_to_goal_m", "next_turn", "next_turn_distance_m")
STEP_FACTS = ("observable", "privileged")


def _step_facts(t: Trajectory, i: int, mode: str = "observable") -> dict[str, Any]:
    return _label_facts(t, t.steps[i], mode)


def _label_facts(t: Trajectory, s, mode: str = "observable") -> dict[str, Any]:
    """The facts of one ``StepLabel`` ``s`` of trajectory ``t`` (a step, or a stop view)."""
    if mode not in STEP_FACTS:
        raise ValueError(f"data.step_facts must be one of {list(STEP_FACTS)}, got {mode!r}")
    objs = sorted(s.objects_in_view, key=lambda o: o.distance_m)
    facts = {
        "room": s.room,
        "progress": _r(s.progress),
        "distance_to_goal_m": _r(s.distance_to_goal_m),
        "next_turn": s.next_turn,
        "next_turn_distance_m": _r(s.next_turn_distance_m),
        "obstacle_ahead_m": _r(s.obstacle_ahead_m),
        "objects": [
            {"category": o.category, "color": o.color, "room": o.room,
             "bearing_deg": round(math.degrees(o.bearing_rad)), "distance_m": _r(o.distance_m, 1)}
            for o in objs[:6]
        ],
        "action": {"vx": _r(s.action.vx), "vy": _r(s.action.vy), "omega": _r(s.action.omega), "behavior": s.action.behavior},
        "skill": s.skill,
        "goal": t.goal_description,
        "embodiment": t.embodiment,
    }
    if mode == "observable":
        for k in PRIVILEGED_STEP_FACTS:
            facts.pop(k)
    return facts


def _objects(s, cfg: DataConfig) -> dict[str, Any] | None:
    """The object list of the ``StepLabel`` ``s`` (its current frame) when the data engine writes
    them; an episode sample gets that of its last sampled frame, as its RGB frames end there."""
    return object_list(s.objects_in_view, s.room) if cfg.object_list else None


def _history(t: Trajectory, i: int, n: int, part_of=None) -> list[dict[str, Any]]:
    return trajectory_history(t.steps, i, n, part_of)


def _existing(folder: Path, paths: list[str]) -> list[str]:
    return [p for p in paths if (folder / p).exists()]


def _rgb_steps(t: Trajectory, i: int, history_frames: int, stride: int = 1) -> list[int]:
    """The step indices of the RGB frames of step ``i``'s sample, oldest first: ``history_frames``
    past ones, ``stride`` steps apart, as ``history.frame_steps`` picks them (the first step's
    once for those before it), then step ``i``'s own."""
    return [t.steps[j].step_index for j in sorted(set(frame_steps(i, history_frames + 1, stride)))]


def _step_frames(folder: Path, t: Trajectory, i: int, history_frames: int, stride: int = 1) -> dict[str, list[str]]:
    """The frames of step ``i``'s sample: its RGB frames (``_rgb_steps``) and the current depth
    and points."""
    idx = _rgb_steps(t, i, history_frames, stride)
    frames: dict[str, list[str]] = {}
    rgb = _existing(folder, [frame_paths(k)["rgb"] for k in idx])
    if rgb and rgb[-1] == frame_paths(t.steps[i].step_index)["rgb"]:
        frames["rgb"] = rgb
    for mod in ("depth", "point"):
        cur = _existing(folder, [frame_paths(t.steps[i].step_index)[mod]])
        if cur:
            frames[mod] = cur
    return frames


def nav_segments(t: Trajectory, max_cm: float, max_deg: float, targets_only: bool = False) -> list[tuple[int, NavCommand]]:
    """Runs of identical nav primitives as ``(start position in steps, merged command)``.
    ``targets_only``: leave out perturbed steps (``StepLabel.perturbed``; a run ends at one)."""
    segs: list[tuple[int, NavCommand]] = []
    i = 0
    n = len(t.steps)
    while i < n:
        text = t.steps[i].nav_action
        if not text or (targets_only and t.steps[i].perturbed):
            i += 1
            continue
        try:
            cmd = NavCommand.parse(text)
        except ValueError as e:
            raise ValueError(f"trajectory {t.episode_id} step {t.steps[i].step_index}: nav_action: {e}") from None
        if cmd.kind == "stop":
            segs.append((i, cmd))
            i += 1
            continue
        cap = max_cm if cmd.kind == "forward" else max_deg
        total, j = cmd.amount, i + 1
        while j < n and t.steps[j].nav_action and not (targets_only and t.steps[j].perturbed):
            nxt = NavCommand.parse(t.steps[j].nav_action)
            if nxt.kind != cmd.kind or total + nxt.amount > cap + 1e-9:
                break
            total += nxt.amount
            j += 1
        segs.append((i, NavCommand(cmd.kind, round(total, 1))))
        i = j
    return segs


def nav_plan(t: Trajectory, max_cm: float = 1e9, max_deg: float = 1e9) -> str:
    """The whole episode as merged nav commands joined by ``; `` (the episode answer); a step
    that ran a skill in place (grasp, lift, unload, ...) is named by the skill, once per run."""
    cmds: list[str] = []
    for i, c in nav_segments(t, max_cm, max_deg):
        b = t.steps[i].action.behavior
        if c.kind == "stop" and b not in ("locomotion", "stop"):
            if b != "transport" and (not cmds or cmds[-1] != b):
                cmds.append(b)
            continue
        cmds.append(c.text())
    if not cmds:  # no nav labels (e.g. a QUARD log): describe the behaviors instead
        seq: list[str] = []
        for s in t.steps:
            if not seq or seq[-1] != s.action.behavior:
                seq.append(s.action.behavior)
        return "; ".join(seq) or "stop"
    if cmds[-1] != "stop" and t.success:
        cmds.append("stop")
    return "; ".join(cmds)


def _episode_facts(t: Trajectory, max_cm: float, max_deg: float) -> dict[str, Any]:
    rooms: list[str] = []
    seen: dict[str, dict[str, Any]] = {}
    for s in t.steps:
        if s.room and (not rooms or rooms[-1] != s.room):
            rooms.append(s.room)
        for o in s.objects_in_view:
            d = seen.setdefault(o.object_id, {"category": o.category, "color": o.color, "room": o.room, "seen": 0, "closest_m": o.distance_m})
            d["seen"] += 1
            d["closest_m"] = min(d["closest_m"], o.distance_m)
    salient = sorted(seen.values(), key=lambda d: (-d["seen"], d["closest_m"]))[:4]
    for d in salient:
        d["closest_m"] = _r(d["closest_m"], 1)
    segs = nav_segments(t, max_cm, max_deg)
    forward_m = sum(c.amount for _, c in segs if c.kind == "forward") / 100.0
    turns = [f"{c.kind} {c.amount:g}" for _, c in segs if c.kind in ("left", "right")]
    behaviors = sorted({s.action.behavior for s in t.steps} - {"locomotion", "stop"})
    last = t.steps[-1] if t.steps else None
    return {
        "success": t.success,
        "steps": len(t.steps),
        "rooms": rooms,
        "salient_objects": salient,
        "forward_m": round(forward_m, 2),
        "turns": turns,
        "behaviors": behaviors,
        "final_distance_to_goal_m": _r(last.distance_to_goal_m) if last else None,
        "goal": t.goal_description,
        "embodiment": t.embodiment,
        "suite": t.suite,
    }


# --------------------------------------------------------------------------------------
# Planning
# --------------------------------------------------------------------------------------


def _view_requests(src: SourceTrajectory, t: Trajectory, folder: Path, cfg: DataConfig, kind: str, frames_of,
                   common: dict[str, Any], with_part=lambda facts, label: facts, part_of=None) -> list[AnnotationRequest]:
    """Step samples for the extra views in ``t.extras[kind]`` ("stop_views" / "decoy_views"): each
    view's label has the ``step_index`` of the trajectory step whose history and earlier frames
    it takes; its own frame replaces that step's. ``with_part(facts, label)``: the facts' last
    touch (the instruction's current sentence, ``_candidates``); ``part_of(label)``: the history
    entries' sentence (``history.trajectory_history``)."""
    from ..schema import format_step_answer
    from ..trajectory import step_label_from_dict

    index = {s.step_index: i for i, s in enumerate(t.steps)}
    name = kind.removesuffix("_views") + "view"  # stopview | decoyview
    out = []
    for k, v in enumerate(t.extras.get(kind) or []):
        lab = step_label_from_dict(v)
        i = index.get(lab.step_index)
        if i is None:
            raise ValueError(f"{folder / 'trajectory.json'}: extras.{kind}[{k}].step_index {lab.step_index} is not a step of the trajectory")
        before: list[str] = []  # the frames before step i, as that step's sample has them
        if i > 0 and cfg.history_frames > 0:
            before = _existing(folder, [frame_paths(k)["rgb"] for k in _rgb_steps(t, i, cfg.history_frames, cfg.frame_stride)[:-1]])
        paths = frames_of(k)
        frames = {m: _existing(folder, [paths[m]]) for m in ("rgb", "depth", "point")}
        if frames["rgb"]:
            frames["rgb"] = before + frames["rgb"]
        out.append(AnnotationRequest(
            id=f"{src.key}-{name}-{k:02d}", granularity="step", step_index=lab.step_index,
            history=_history(t, i, cfg.history_steps, part_of), frames={m: f for m, f in frames.items() if f},
            facts=with_part(_label_facts(t, lab, cfg.step_facts), lab), expert_answer=format_step_answer(lab.action),
            expert_action=lab.action.to_dict(),
            objects=_objects(lab, cfg), **common,
        ))
    return out


def task_parts(t: Trajectory) -> list[tuple[str, str | None]]:
    """The sentences of an episode without route parts, each with the behavior that starts it
    (None: from the first step): a G1 trial's pick and carry
    (tasks.manipulation.g1_instruction_parts), any other's whole instruction."""
    if t.suite == "g1":
        from ..tasks.manipulation import g1_instruction_parts

        return g1_instruction_parts(t.instruction)
    return [(t.instruction.strip(), None)]


def g1_phase_goals(t: Trajectory, folder: str | Path) -> list[tuple[str, str | None, str]]:
    """A G1 trial's goal per phase (``DataConfig.g1_phase_goals``), as ``(goal, starting
    behavior, target)``: the furniture the object stands on from the first step (goal "the beige
    table", target "the purple book on the beige table"), then, for a trial that carries it, the
    furniture it goes to from the first ``transport`` (goal and target "the blue cabinet"). The
    goal is what a step rationale says is in view or not: furniture a 64 px frame shows from
    metres away, named with its colour, where the object itself is a few pixels until the robot
    is there. Read from the scene's map (``semantic_map.json``: the target's ``on_surface``) and
    the instruction's carry sentence (tasks.manipulation.g1_instruction_parts)."""
    from ..tasks.manipulation import g1_instruction_parts

    where = Path(folder) / SEMANTIC_MAP_FILE
    try:
        objs = {o["object_id"]: o for o in json.loads(where.read_text(encoding="utf-8"))["objects"]}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{folder}: g1_phase_goals needs the scene's map {where}: {e}") from None
    oid = (t.extras.get("episode") or {}).get("goal_object_id")
    if oid not in objs or objs[oid].get("on_surface") not in objs:
        raise ValueError(f"{folder}: extras.episode.goal_object_id {oid!r} is not an object on a surface of {where}")

    def name(o: dict[str, Any]) -> str:
        return f"{o.get('color') or ''} {o['category'].replace('_', ' ')}".strip()

    target, support = objs[oid], objs[objs[oid]["on_surface"]]
    goals = [(f"the {name(support)}", None, f"the {name(target)} on the {name(support)}")]
    parts = g1_instruction_parts(t.instruction)
    if len(parts) > 1 and parts[1][1] == "transport":
        dest = parts[1][0].rstrip(".").rsplit(" on the ", 1)[-1]
        if not any(name(o) == dest for o in objs.values() if not o.get("graspable")):
            raise ValueError(f"{folder}: the instruction's destination {dest!r} is no furniture of {where}")
        goals.append((f"the {dest}", "transport", f"the {dest}"))
    return goals


def phase_starts(phases: list[tuple[str, str | None]], steps) -> list[int | None]:
    """The step index at which each sentence of ``phases`` (``task_parts``) starts: the first
    step of its starting behavior (0 for the first sentence, None when the behavior never comes)."""
    return [0] + [next((x.step_index for x in steps if x.action.behavior == start), None) for _, start in phases[1:]]


def phase_at(starts: list[int | None], s) -> int:
    """The index of the phase under way at step label ``s``, given the ``phase_starts``: the
    last one started by then; the stop is the last one's (as a route's stop is its goal sentence)."""
    if s.action.behavior == "stop":
        return len(starts) - 1
    return max((j for j, first in enumerate(starts) if first is not None and s.step_index >= first), default=0)


def task_part_at(phases: list[tuple[str, str | None]], starts: list[int | None], s) -> str:
    """The sentence of ``phases`` carried out at step label ``s``, given their ``phase_starts``."""
    return phases[phase_at(starts, s)][0]


def _candidates(src: SourceTrajectory, cfg: DataConfig) -> dict[str, list[AnnotationRequest]]:
    from ..schema import format_step_answer

    t, folder = src.traj, src.folder.resolve()
    objs, rooms = scene_vocabulary(t)
    lex = lexicon_for(objs, rooms)
    targets = lex.targets(t.instruction) or lex.targets(t.goal_description)  # the goal last
    common = dict(
        traj_key=src.key, folder=str(folder), episode_id=t.episode_id, split=t.split, embodiment=t.embodiment,
        suite=t.suite, scene_id=t.scene_id, instruction=t.instruction, scene_objects=objs, scene_rooms=rooms,
        targets=targets, source=t.source, scene_colors=scene_colors(t),
    )
    out: dict[str, list[AnnotationRequest]] = {g: [] for g in GRANULARITY_ORDER}
    if not t.steps:
        return out
    parts = cfg.instruction_parts.get(t.episode_id)
    phases = task_parts(t) if cfg.task_parts and not parts else None
    starts = phase_starts(phases, t.steps) if phases else None
    goals = g1_phase_goals(t, folder) if cfg.g1_phase_goals and t.suite == "g1" else None
    goal_starts = phase_starts([(g, b) for g, b, _ in goals], t.steps) if goals else None

    def sentence_at(s) -> str | None:
        """The instruction's sentence being carried out at step label ``s``: the route's
        (tasks.instructions.current_part; the goal's sentence at the stop) or the task's phase."""
        if parts:
            from ..tasks.instructions import current_part

            return current_part(parts, s.distance_to_goal_m, at_goal=s.action.behavior == "stop")
        if phases:
            return task_part_at(phases, starts, s)
        return None

    def with_part(facts: dict[str, Any], s) -> dict[str, Any]:
        sentence = sentence_at(s)
        if sentence is not None:
            facts["instruction_part"] = sentence
        if goals:  # the phase's goal (g1_phase_goals): what is claimed in view, and the target named
            facts["goal"], _, facts["goal_target"] = goals[phase_at(goal_starts, s)]
        return facts

    part_of = None
    if (parts or phases) and cfg.history_parts:
        from ..history import part_phrase

        def part_of(s) -> str:
            """A history entry's sentence: the one its step's rationale names."""
            return part_phrase(sentence_at(s))

    # episode
    k = max(1, cfg.episode_frames)
    picks = sorted({round(j * (len(t.steps) - 1) / max(1, k - 1)) for j in range(k)})
    ep_frames = {"rgb": _existing(folder, [frame_paths(t.steps[j].step_index)["rgb"] for j in picks])}
    out["episode"].append(AnnotationRequest(
        id=f"{src.key}-episode", granularity="episode", step_index=None,
        history=_history(t, len(t.steps), cfg.history_steps * 4), frames={m: v for m, v in ep_frames.items() if v},
        facts=_episode_facts(t, cfg.nav_max_cm, cfg.nav_max_deg), expert_answer=nav_plan(t, cfg.nav_max_cm, cfg.nav_max_deg),
        objects=_objects(t.steps[picks[-1]], cfg), **common,  # the last sampled frame is the current one
    ))
    # step (a perturbed step is history for later steps, never a target)
    for i, s in enumerate(t.steps):
        if s.perturbed:
            continue
        out["step"].append(AnnotationRequest(
            id=f"{src.key}-step-{s.step_index:04d}", granularity="step", step_index=s.step_index,
            history=_history(t, i, cfg.history_steps, part_of), frames=_step_frames(folder, t, i, cfg.history_frames, cfg.frame_stride),
            facts=with_part(_step_facts(t, i, cfg.step_facts), s), expert_answer=format_step_answer(s.action),
            expert_action=s.action.to_dict(), objects=_objects(s, cfg), **common,
        ))
    # stop views (sim.expert.StopViews): the final stop seen from other poses, with its history;
    # decoy views (sim.expert.DecoyViews): other objects close ahead, with the nearest step's history
    last = len(t.steps) - 1
    if t.steps[last].action.behavior == "stop":
        from ..sim.expert import decoy_view_frames, stop_view_frames

        for kind, frames_of in (("stop_views", stop_view_frames), ("decoy_views", decoy_view_frames)):
            out["step"].extend(_view_requests(src, t, folder, cfg, kind, frames_of, common, with_part, part_of))
    # nav
    for i, cmd in nav_segments(t, cfg.nav_max_cm, cfg.nav_max_deg, targets_only=True):
        s = t.steps[i]
        facts = with_part(_step_facts(t, i, cfg.step_facts), s)
        facts["nav_command"] = cmd.text()
        out["nav"].append(AnnotationRequest(
            id=f"{src.key}-nav-{s.step_index:04d}", granularity="nav", step_index=s.step_index,
            history=_history(t, i, cfg.history_steps, part_of), frames=_step_frames(folder, t, i, cfg.history_frames, cfg.frame_stride),
            facts=facts, expert_answer=cmd.text(), objects=_objects(s, cfg), **common,
        ))
    for g in out:  # a sample needs at least one observation
        out[g] = [r for r in out[g] if r.frames]
    return out


def mix_counts(available: dict[str, int], mix: dict[str, float]) -> dict[str, int]:
    """The largest counts with ``count[g] / count[h] == mix[g] / mix[h]`` that fit ``available``.

    A granularity with weight 0, or with no candidates at all, gets 0 (and leaves the others).
    """
    w = {g: float(mix.get(g, 0.0)) for g in GRANULARITY_ORDER}
    active = [g for g in GRANULARITY_ORDER if w[g] > 0 and available.get(g, 0) > 0]
    if not active:
        return {g: 0 for g in GRANULARITY_ORDER}
    scale = min(available[g] / w[g] for g in active)
    return {g: (min(available[g], int(math.floor(scale * w[g] + 1e-9))) if g in active else 0) for g in GRANULARITY_ORDER}


def plan_requests(sources: list[SourceTrajectory], cfg: DataConfig) -> list[AnnotationRequest]:
    """All requests of a run, in a fixed order (by granularity, then trajectory, then step)."""
    check_split(sources)
    keys = [s.key for s in sources]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ValueError(f"two trajectories share the key(s) {dup} (suite + episode_id must be unique)")
    pools: dict[str, list[AnnotationRequest]] = {g: [] for g in GRANULARITY_ORDER}
    for src in sorted(sources, key=lambda s: s.key):
        for g, reqs in _candidates(src, cfg).items():
            pools[g].extend(reqs)
    counts = mix_counts({g: len(v) for g, v in pools.items()}, cfg.mix)
    out: list[AnnotationRequest] = []
    for g in GRANULARITY_ORDER:
        pool = pools[g]
        rng = random.Random(f"{cfg.seed}-{g}")
        chosen = set(rng.sample(range(len(pool)), counts[g])) if counts[g] < len(pool) else set(range(len(pool)))
        out.extend(r for j, r in enumerate(pool) if j in chosen)
    return out
