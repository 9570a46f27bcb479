"""The six QUARD tasks on the Go2 as simulated episodes (rules: ``quard_rules``).

Each episode is a small scene built from a seed: one room (Distinguish, Go-to, Go-avoid,
Unload) or two rooms joined by a doorway (Go-through: the doorway is the gate; Crawl: a low
bar across it), with the task's objects added as ``extra_objects``. Instructions follow
QUARD's phrasing ("Go to the red ball", "Crawl under the bar in front of you", ...).
Episodes carry their ``QuardGoal`` in ``EpisodeSpec.params["quard"]`` so that a log can be
rescored; the step limit is the task's time limit over the control period.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import Any

import numpy as np

from .quard_rules import CRAWL_OFFSET, GO_THROUGH_OFFSET, QUARD_TASKS, QuardGoal, time_limit_steps

TARGET_KINDS = (("ball", "sphere", 0.30), ("cube", "box", 0.30), ("cone", "cylinder", 0.35), ("box", "box", 0.40))
QUARD_COLORS = ("red", "green", "blue", "yellow", "purple", "orange", "white", "black")
QUARD_SPLIT_BASE = {"train": 0, "val_seen": 0, "val_unseen": 900_000, "test": 950_000}
ROOM = (7.0, 5.0)
TWO_ROOMS = (4.0, 4.0)


def _obj(oid: str, cat: str, shape: str, color: str, x: float, y: float, s: float, collides: bool = True, **kw) -> dict[str, Any]:
    size = [s, s, s] if shape != "box" or cat != "tray" else [s, s, 0.04]
    return {"object_id": oid, "category": cat, "color": color, "shape": shape, "position": [x, y, size[2] / 2],
            "size": size, "yaw": 0.0, "collides": collides, "kind": "custom", **kw}


def quard_episode(task: str, split: str, index: int, control_period_s: float = 0.25):
    """One QUARD episode (deterministic from task, split and index) as an ``EpisodeSpec``."""
    from ..sim.episode import EpisodeSpec
    from ..sim.scenes import generate_scene, scene_seeds
    from ..types import Pose2D

    if task not in QUARD_TASKS:
        raise ValueError(f"unknown QUARD task {task!r}; known: {list(QUARD_TASKS)}")
    t_no = QUARD_TASKS.index(task)
    base_split = "train" if split == "val_seen" else split
    if not 0 <= index < 1000:
        raise ValueError(f"QUARD episode index must be in 0..999, got {index}")
    seed = scene_seeds(base_split, 1)[0] + 40_000 + 1000 * t_no + index  # a distinct scene per episode
    rng = np.random.default_rng([seed, t_no, 7 if split == "val_seen" else 3])
    colors = list(rng.permutation(QUARD_COLORS))
    kinds = [TARGET_KINDS[int(i)] for i in rng.permutation(len(TARGET_KINDS))]
    W, D = ROOM
    params: dict[str, Any] = {}
    held = None
    extra: list[dict[str, Any]] = []
    opts: dict[str, Any] = {"n_rooms": 1, "room_size": list(ROOM), "furniture": False, "obstacles": False}
    x0, y0 = 0.05, 0.05  # interior origin of room 0 (walls are 0.1 m thick)
    if task in ("go_to", "go_avoid", "distinguish"):
        sx, sy = x0 + 1.0, y0 + D / 2 + float(rng.uniform(-1.0, 1.0))
        if task == "distinguish":
            n = 3
            ys = y0 + D / 2 + np.array([-1.4, 0.0, 1.4]) + float(rng.uniform(-0.2, 0.2))
            tx = x0 + float(rng.uniform(3.2, 4.5))
            for i in range(n):
                cat, shape, s = kinds[i]
                extra.append(_obj(f"target_{i}", cat, shape, colors[i], tx, float(ys[i]), s))
            k = int(rng.integers(n))
            target = extra[k]
            yaw = float(rng.uniform(-0.6, 0.6))
            if abs(math.atan2(target["position"][1] - sy, tx - sx) - yaw) < math.radians(10):
                yaw += 0.5  # start clearly not facing the target
            name = f"{target['color']} {target['category']}"
            others = [f"{o['color']} {o['category']}" for o in extra if o is not target]
            instr = f"Distinguish the {name} from the {others[0]} and the {others[1]}, and face the {name}."
        else:
            cat, shape, s = kinds[0]
            tx, ty = x0 + float(rng.uniform(4.8, 6.2)), y0 + D / 2 + float(rng.uniform(-1.2, 1.2))
            extra.append(_obj("target_0", cat, shape, colors[0], tx, ty, s))
            target = extra[0]
            yaw = math.atan2(ty - sy, tx - sx) + float(rng.uniform(-0.5, 0.5))
            name = f"{target['color']} {target['category']}"
            if task == "go_avoid":
                mx, my = (sx + tx) / 2, (sy + ty) / 2
                extra.append(_obj("obstacle_0", "box", "box", colors[1], mx, my, 0.6))
                instr = f"Go to the {name} and avoid the {colors[1]} box in the way."
            else:
                instr = f"Go to the {name}."
        goal = QuardGoal(task, (target["position"][0], target["position"][1]))
        goal_xy = goal.target_xy
    elif task in ("go_through", "crawl"):
        W2, D2 = TWO_ROOMS
        opts = {"n_rooms": 2, "room_size": [W2, D2], "furniture": False, "obstacles": False}
        if task == "crawl":
            opts.update(low_bars=1, low_bar_height_m=0.33)
        scene = generate_scene(seed, base_split, opts)
        door = scene.doors[0]  # the wall between the two rooms, passed along +x
        sx, sy = door.center[0] - float(rng.uniform(1.6, 2.2)), door.center[1] + float(rng.uniform(-0.6, 0.6))
        sy = min(max(sy, 0.6), D2 - 0.6)
        yaw = float(rng.uniform(-0.4, 0.4))
        goal = QuardGoal(task, door.center, axis_yaw=0.0, opening_half_width_m=door.width / 2, band_half_depth_m=0.3)
        goal_xy = goal.success_point
        if task == "go_through":
            instr = "Go through the doorway in front of you."
        else:
            instr = "Crawl under the orange bar in front of you and keep going to the other side."
        params["door_width_m"] = door.width
    else:  # unload
        sx, sy = x0 + 1.0, y0 + D / 2 + float(rng.uniform(-1.0, 1.0))
        tx, ty = x0 + float(rng.uniform(3.5, 4.8)), y0 + D / 2 + float(rng.uniform(-1.2, 1.2))
        extra.append(_obj("tray_0", "tray", "box", colors[0], tx, ty, 0.45, collides=False))
        extra.append({"object_id": "ball_0", "category": "ball", "color": colors[1], "shape": "sphere",
                      "position": [sx, sy, 0.05], "size": [0.1, 0.1, 0.1], "graspable": True, "collides": False, "kind": "small"})
        held = "ball_0"
        yaw = math.atan2(ty - sy, tx - sx) + float(rng.uniform(-0.6, 0.6))
        goal = QuardGoal(task, (tx, ty))
        goal_xy = goal.target_xy
        instr = f"Carry the {colors[1]} ball to the {colors[0]} tray and unload it there."
    if extra:
        opts["extra_objects"] = extra
    params["quard"] = asdict(goal)
    return EpisodeSpec(
        episode_id=f"quard-{task}-{split}-{index:03d}",
        scene_seed=int(seed),
        robot="go2",
        split=base_split,
        start=Pose2D(float(sx), float(sy), float(yaw)),
        goal_xy=(float(goal_xy[0]), float(goal_xy[1])),
        goal_radius_m=1.0,
        instruction=instr,
        task=f"quard_{task}",
        params=params,
        max_steps=time_limit_steps(task, control_period_s),
        scene_options=opts,
        held_object=held,
    )


def quard_goal(spec) -> QuardGoal:
    d = dict(spec.params["quard"])
    d["target_xy"] = tuple(d["target_xy"])
    return QuardGoal(**d)


def quard_plan(spec) -> list[dict[str, Any]]:
    """The oracle's stages for a QUARD episode (privileged: it knows the goal geometry)."""
    g = quard_goal(spec)
    t = g.task
    if t in ("go_to", "go_avoid"):
        return [{"kind": "goto", "xy": g.target_xy, "tol": 0.7}, {"kind": "stop"}]
    if t == "distinguish":
        return [{"kind": "face", "xy": g.target_xy, "tol": 2.0}, {"kind": "stop"}]
    beyond = g.offset_point((GO_THROUGH_OFFSET[0] + 0.2, 0.0) if t == "go_through" else (CRAWL_OFFSET[0] + 0.2, 0.0))
    if t == "go_through":
        return [{"kind": "goto", "xy": beyond, "tol": 0.3}, {"kind": "stop"}]
    if t == "crawl":
        zone = (tuple(g.target_xy), g.axis_yaw, 1.0)
        return [{"kind": "goto", "xy": beyond, "tol": 0.3, "crawl_zone": zone}, {"kind": "stop"}]
    # unload: put the carried ball (which rides behind the body centre) over the tray, drop it
    return [
        {"kind": "goto", "xy": g.target_xy, "tol": 0.5},
        {"kind": "goto", "xy": g.target_xy, "tol": 0.02, "precise": True, "extra": {"carry_offset": CARRY_OFFSET_GO2}},
        {"kind": "skill", "name": "unload"},
        {"kind": "stop"},
    ]


CARRY_OFFSET_GO2 = (-0.05, 0.0)  # sim.robots.GO2.carry_pos (x, y): where the carried ball rides
