"""G1 mobile manipulation in three scenarios of rising difficulty (the paper's G1 tables).

=============  ===============================================  ==============================
scenario       scene                                            site tolerance (m / degrees)
=============  ===============================================  ==============================
tabletop       2-3 furnished rooms; targets on table/desk/       0.50 / 30
               counter tops (near-field manipulation)
shelf          2-3 rooms; targets on shelf levels and cabinet    0.35 / 20 (manipulation-site
               tops                                              alignment)
cluttered      3-4 rooms, obstacles, more objects per surface;   0.45 / 25
               any reachable surface
=============  ===============================================  ==============================

Four tasks per scenario, ``TRIALS`` (10) trials each by default:

* ``pick``: navigate, approach, grasp and lift the named object;
* ``search_pick``: the same, starting facing away from it (search first);
* ``pick_place``: pick, transport and place it on the nearest other surface;
* ``long_horizon``: pick, transport to a surface in another room (farthest available), place.

The target is always a small graspable object the G1's arm can reach from a free standing
point in front of its support (checked with the arm's inverse kinematics when the episode is
made). Success and failure attribution: ``mobilevla.tasks.g1_rules``.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from functools import lru_cache
from typing import Any

import numpy as np

from .g1_rules import G1Goal

G1_TASKS = {s: ("pick", "search_pick", "pick_place", "long_horizon") for s in ("tabletop", "shelf", "cluttered")}
TRIALS = 10
SITE_TOL = {"tabletop": (0.50, 30.0), "shelf": (0.35, 20.0), "cluttered": (0.45, 25.0)}
SUPPORTS = {
    "tabletop": ("table", "desk", "counter"),
    "shelf": ("shelf", "cabinet"),
    "cluttered": ("table", "desk", "counter", "nightstand", "coffee_table", "shelf", "cabinet", "sink"),
}
PLACE_SUPPORTS = ("table", "desk", "counter", "cabinet", "nightstand", "sink")
SCENE_OPTS = {
    "tabletop": {"min_rooms": 2, "max_rooms": 3, "obstacles": False, "max_small_per_surface": 2},
    "shelf": {"min_rooms": 2, "max_rooms": 3, "obstacles": False, "max_small_per_surface": 2},
    "cluttered": {"min_rooms": 3, "max_rooms": 4, "obstacles": True, "max_small_per_surface": 3},
}
REACH_MARGIN_M = 0.10  # the live arm must end within the grasp radius: keep away from full stretch
LIFT_CHECK_M = 0.17  # the lift skill raises the object 15 cm: that must be reachable too
MIN_CARRY_M = 1.0  # the place stand point is at least this far from the pick one (a real transport)
PLACE_CLEARANCE_M = 0.11  # one lift raises 0.15 m: a higher destination needs a second lift
LIFT_M = 0.15
STAND_DIST = (0.42, 0.47, 0.52, 0.57)
SHOULDER_Z = 1.05  # G1 shoulder height when standing (sim.robots.G1: stand_z 0.70 + 0.35)
_SEED_OFFSET = {"tabletop": 10_000, "shelf": 20_000, "cluttered": 30_000}  # inside the split's 50K seed range
MAX_STEPS = {"pick": 160, "search_pick": 200, "pick_place": 240, "long_horizon": 400}


def scene_options(scenario: str, task: str) -> dict[str, Any]:
    """The scenario's scene options (a long-horizon task needs other rooms to carry into)."""
    opt = dict(SCENE_OPTS[scenario])
    if task == "long_horizon":
        opt["min_rooms"] = max(3, opt["min_rooms"])
        opt["max_rooms"] = max(opt["min_rooms"], opt["max_rooms"])
    return opt


def _words(s: str) -> str:
    return s.replace("_", " ")


@lru_cache(maxsize=16)
def _scene_grid(seed: int, split: str, scenario: str, task: str):
    from ..sim.navgrid import NavGrid
    from ..sim.robots import G1
    from ..sim.scenes import generate_scene

    scene = generate_scene(seed, split, scene_options(scenario, task))
    grid = NavGrid.for_scene(scene, G1.nav_radius, z_range=G1.collision_z_range(G1.stand_z))
    return scene, grid


def _front(sup) -> tuple[float, float]:
    """Unit vector of a support's front side (its local +y), where small objects sit."""
    return (-math.sin(sup.yaw), math.cos(sup.yaw))


def _reachable(stand: tuple[float, float], yaw: float, xyz) -> bool:
    from ..sim.robots import G1, arm_ik

    arm = G1.arm
    c, s = math.cos(yaw), math.sin(yaw)
    for sy in (arm.shoulder[1], -arm.shoulder[1]):
        sx_w = stand[0] + c * arm.shoulder[0] - s * sy
        sy_w = stand[1] + s * arm.shoulder[0] + c * sy
        dx, dy, dz = xyz[0] - sx_w, xyz[1] - sy_w, xyz[2] - SHOULDER_Z
        local = (c * dx + s * dy, -s * dx + c * dy, dz)
        # keep a margin: the live arm must also end within the grasp radius
        lifted = (local[0], local[1], local[2] + LIFT_CHECK_M)
        if all(arm_ik(arm, q) is not None and math.dist((0, 0, 0), q) < arm.reach_m - REACH_MARGIN_M for q in (local, lifted)):
            return True
    return False


def _site_for(grid, sup, xyz) -> tuple[tuple[float, float], float] | None:
    """A free standing point in front of ``sup`` from which ``xyz`` is in reach, and the yaw facing it."""
    fx, fy = _front(sup)
    for d in STAND_DIST:
        for lat in (0.0, 0.12, -0.12):
            p = (xyz[0] + fx * d - fy * lat, xyz[1] + fy * d + fx * lat)
            if not grid.is_free(p):
                continue
            yaw = math.atan2(xyz[1] - p[1], xyz[0] - p[0])
            if _reachable(p, yaw, xyz):
                return p, yaw
    return None


def _place_point(sup) -> tuple[float, float, float]:
    c, s = math.cos(sup.yaw), math.sin(sup.yaw)
    u, v = 0.0, sup.size[1] / 2 - 0.15
    top = max(sup.surfaces) if sup.surfaces else sup.size[2]
    return (sup.position[0] + c * u - s * v, sup.position[1] + s * u + c * v, top)


def g1_episode(scenario: str, task: str, split: str, index: int):
    """(EpisodeSpec, oracle plan, G1Goal as a dict) of one trial. Deterministic."""
    from ..sim.episode import EpisodeSpec
    from ..sim.scenes import scene_seeds
    from ..types import Pose2D

    if scenario not in G1_TASKS or task not in G1_TASKS[scenario]:
        raise ValueError(f"unknown G1 scenario/task {scenario}/{task}; known: {G1_TASKS}")
    base_split = "train" if split == "val_seen" else split
    t_no = G1_TASKS[scenario].index(task)
    if not 0 <= index < 100:
        raise ValueError(f"G1 trial index must be in 0..99, got {index}")
    for attempt in range(40):
        seed = scene_seeds(base_split, 1)[0] + _SEED_OFFSET[scenario] + 2500 * t_no + 25 * index + attempt
        made = _try_episode(scenario, task, base_split, seed, index, salt=7 if split == "val_seen" else 3)
        if made is not None:
            break
    else:
        raise RuntimeError(f"could not make a G1 {scenario}/{task} episode for trial {index}")
    goal, start, plan, instr, target_id = made
    steps = MAX_STEPS[task]
    spec = EpisodeSpec(
        episode_id=f"g1-{scenario}-{task}-{split}-{index:02d}", scene_seed=int(seed), robot="g1", split=base_split,
        start=Pose2D(*start), goal_xy=goal.site_xy, goal_object_id=target_id, goal_radius_m=goal.site_tol_m,
        instruction=instr, task=f"g1_{task}", params={"scenario": scenario}, max_steps=steps,
        scene_options=scene_options(scenario, task),
    )
    return spec, plan, asdict(goal)


def _try_episode(scenario: str, task: str, split: str, seed: int, index: int, salt: int = 3):
    scene, grid = _scene_grid(seed, split, scenario, task)
    rng = np.random.default_rng([seed, index, 5, salt])  # val_seen: train scenes, other targets and starts
    objs = {o.object_id: o for o in scene.objects}
    comp = grid.largest_component()
    cands = []
    for o in scene.objects:
        if not o.graspable or o.on_surface is None:
            continue
        sup = objs[o.on_surface]
        if sup.category not in SUPPORTS[scenario]:
            continue
        site = _site_for(grid, sup, o.position)
        if site is None or not comp[grid.cell(site[0])]:
            continue
        cands.append((o, sup, site))
    if not cands:
        return None
    tol_m, tol_deg = SITE_TOL[scenario]
    order = [int(i) for i in rng.permutation(len(cands))]
    chosen = None
    for ci in order:
        o, sup, (site, site_yaw) = cands[ci]
        place = _choose_place(scene, grid, comp, task, o, sup, site) if task in ("pick_place", "long_horizon") else (None, None, None, None)
        if place is not None:
            chosen = (o, sup, site, site_yaw, place)
            break
    if chosen is None:
        return None
    o, sup, site, site_yaw, (place_xy, place_site, place_yaw, place_sup) = chosen
    # start: free, reachable, 2.5-8 m (geodesic) from the site
    start = None
    for _ in range(300):
        p = grid.sample_free(rng, comp)
        d = grid.geodesic_distance(p, site)
        if 2.5 <= d <= 8.0:
            start = p
            break
    if start is None:
        return None
    to_obj = math.atan2(o.position[1] - start[1], o.position[0] - start[0])
    yaw = to_obj + math.pi if task == "search_pick" else to_obj + float(rng.uniform(-0.8, 0.8))
    yaw = math.atan2(math.sin(yaw), math.cos(yaw))
    # distractors: same-category graspable objects elsewhere (the grounding challenge)
    distract = tuple(
        tuple(s[2][0]) for s in cands if s[0].object_id != o.object_id and s[0].category == o.category
    )
    goal = G1Goal(
        scenario=scenario, task=task, target_id=o.object_id, target_xy=(o.position[0], o.position[1]),
        site_xy=(float(site[0]), float(site[1])),
        stages=("grasp", "lift") if task in ("pick", "search_pick") else ("grasp", "lift", "transport", "place"),
        site_tol_m=tol_m, site_tol_deg=tol_deg, place_xy=place_xy, distractor_sites=distract,
    )
    name = f"{o.color} {_words(o.category)}"
    where = f"on the {sup.color} {_words(sup.category)}"
    if task == "pick":
        instr = f"Walk to the {sup.color} {_words(sup.category)}, then pick up the {name} {where} and lift it."
    elif task == "search_pick":
        instr = f"Find the {name}; it is {where} in the {_words(sup.room)}. Pick it up and lift it."
    elif task == "pick_place":
        instr = f"Pick up the {name} {where} and place it on the {place_sup.color} {_words(place_sup.category)}."
    else:
        instr = (f"Go to the {_words(sup.room)}, pick up the {name} {where}, carry it to the "
                 f"{_words(place_sup.room)} and put it on the {place_sup.color} {_words(place_sup.category)}.")
    plan: list[dict[str, Any]] = [
        {"kind": "goto", "xy": goal.site_xy, "tol": 0.5},
        {"kind": "goto", "xy": goal.site_xy, "tol": 0.03, "precise": True, "final_yaw": site_yaw},
        {"kind": "wait", "tol": 2},
        {"kind": "skill", "name": "reach"},
        {"kind": "skill", "name": "grasp"},
        {"kind": "skill", "name": "lift"},
    ]
    if place_xy is not None:
        if place_sup is not None and _place_point(place_sup)[2] > o.z_min + PLACE_CLEARANCE_M:
            # lift again to clear the higher destination (a new lift raises another 15 cm)
            plan += [{"kind": "skill", "name": "transport"}, {"kind": "skill", "name": "lift"}]
        plan += [
            {"kind": "goto", "xy": tuple(place_site), "tol": 0.5},
            {"kind": "goto", "xy": place_xy, "tol": 0.03, "precise": True, "final_yaw": place_yaw,
             "extra": {"carry_offset": "hand", "align_from": tuple(place_site)}},
            {"kind": "wait", "tol": 2},
            {"kind": "skill", "name": "place"},
        ]
    plan.append({"kind": "stop"})
    return goal, (float(start[0]), float(start[1]), float(yaw)), plan, instr, o.object_id


def g1_instruction_parts(instruction: str) -> list[tuple[str, str | None]]:
    """The sentences a G1 instruction is carried out in, each with the behavior that starts it
    (None: the first, from the first step), split where the task's phase changes:

    * ``pick``: the whole instruction, one part;
    * ``search_pick``: "Find the ...; it is on the ... in the ...." until the first ``reach``,
      then "Pick it up and lift it.";
    * ``pick_place``: "Pick up the ... on the ...." until the first ``transport`` (the object is
      lifted and carried), then "Place it on the ....";
    * ``long_horizon``: "Go to the ..., pick up the ... on the ...." until the first
      ``transport``, then "Carry it to the ... and put it on the ....".

    Each part is a sentence of the instruction's own words, so a rationale that opens with it
    names the target and its support with their colours. An instruction of another form is one
    part."""
    s = instruction.strip()
    if " and place it on " in s:
        a, b = s.split(" and place it on ", 1)
        return [(a + ".", None), ("Place it on " + b, "transport")]
    if ", carry it to " in s:
        a, b = s.split(", carry it to ", 1)
        return [(a + ".", None), ("Carry it to " + b, "transport")]
    if s.startswith("Find the ") and ". Pick it up" in s:
        a, b = s.split(". ", 1)
        return [(a + ".", None), (b, "reach")]
    return [(s, None)]


def _choose_place(scene, grid, comp, task, o, sup, site):
    """(place_xy, stand point, yaw, support) for carrying ``o``: the nearest other surface
    (pick_place) or the farthest one in another room (long_horizon); None when none fits."""
    room = scene.room_at(*site)
    options = []
    for p in scene.objects:
        if p.kind != "furniture" or p.category not in PLACE_SUPPORTS or p.object_id == sup.object_id:
            continue
        pp = _place_point(p)
        if pp[2] > o.z_min + 2 * LIFT_M - 0.04:  # two lifts must clear the destination surface
            continue
        ps = _site_for(grid, p, pp)
        if ps is None or not comp[grid.cell(ps[0])]:
            continue
        same = room is not None and scene.room_at(*ps[0]) is room
        if (task == "long_horizon" and same) or math.dist(ps[0], site) < MIN_CARRY_M:
            continue
        options.append((grid.geodesic_distance(site, ps[0]), p, pp, ps))
    if not options:
        return None
    options.sort(key=lambda t: t[0])
    _, p, pp, (ps, yaw) = options[-1] if task == "long_horizon" else options[0]
    return (pp[0], pp[1]), ps, yaw, p


def goal_from_dict(d: dict[str, Any]) -> G1Goal:
    d = dict(d)
    for k in ("target_xy", "site_xy", "place_xy"):
        if d.get(k) is not None:
            d[k] = tuple(d[k])
    d["stages"] = tuple(d["stages"])
    d["distractor_sites"] = tuple(tuple(p) for p in d.get("distractor_sites", ()))
    return G1Goal(**d)
