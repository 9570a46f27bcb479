"""Benchmark suites for the evaluation runner: episodes, the env they run in, and per-episode
scoring. One registry for all four suites:

=======  ======  =====================================================  ==================
suite    robot   episodes                                               default size
=======  ======  =====================================================  ==================
r2r      Go2     R2R-CE-style VLN (``vln_suite``), STOP required         20 per split
rxr      Go2     RxR-CE-style VLN (longer instructions)                  20 per split
quard    Go2     the six QUARD tasks (``quard``)                         25 per task
g1       G1      Tabletop, Shelf/Cabinet, Cluttered x 4 tasks            10 trials per task
=======  ======  =====================================================  ==================
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

from .quard_rules import QUARD_TASKS, QuardState, quard_success
from .vln import VLNEpisode, find_split_files, load_vlnce_episodes, load_vlnce_gt, sim_to_r2r

SUITES = ("r2r", "rxr", "quard", "g1")
DEFAULT_EPISODES = {"r2r": 20, "rxr": 20, "quard": 25, "g1": 10}
VLN_MAX_STEPS = 500
HABITAT = "habitat"  # the pseudo-robot of episodes run by the Habitat backend
SUCCESS_DISTANCE_M = 3.0  # VLN-CE's success distance (mobilevla.eval.metrics.SUCCESS_DISTANCE_M)


@dataclass
class EvalEpisode:
    """What the runner plays: the simulator's ``EpisodeSpec`` plus the suite's metadata.

    reference: dense reference locations (R2R-CE frame, y up) for nDTW; plan: the oracle's
    stages (privileged; policies other than the oracle must not read it).
    """

    episode_id: str
    suite: str
    split: str
    spec: Any  # mobilevla.sim.episode.EpisodeSpec
    max_steps: int
    robot: str
    skills: tuple[str, ...] = ()
    reference: list[list[float]] | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    plan: list[dict[str, Any]] = field(default_factory=list)

    @property
    def instruction(self) -> str:
        return self.spec.instruction

    def oracle_plan(self) -> list[dict[str, Any]]:
        return [dict(s) for s in self.plan]


def make_env(robot: str, image_size: int = 64, render: bool = False):
    """A ``MobileVLAEnv`` for ``robot`` (no rendering by default: the baselines read no pixels).

    ``robot == "habitat"``: the Habitat backend for real MP3D episodes (scenes folder from the
    ``MOBILEVLA_HABITAT_SCENES`` environment variable)."""
    if robot == HABITAT:
        import os

        from .habitat_backend import HabitatVLNEnv

        return HabitatVLNEnv(os.environ.get("MOBILEVLA_HABITAT_SCENES", "data/scene_datasets"))
    from ..sim.config import SimConfig
    from ..sim.env import MobileVLAEnv

    return MobileVLAEnv(SimConfig(robot=robot, image_size=image_size, render=render))


def after_reset(env: Any) -> None:
    """Work around simulator issues found while building the suites (each a no-op once fixed).

    * G1 arm joint ranges: ``sim.world._add_arm`` gives hinge ranges in radians but ``MjSpec``
      compiles angles in degrees by default, so the arm is pinned within a few degrees of zero
      and no reach / grasp can succeed. Set the compiled ranges to the radians of ``ArmSpec``.
    """
    world = getattr(env, "world", None)
    arm = getattr(getattr(world, "robot", None), "arm", None)
    if world is None or arm is None:
        return
    import numpy as np

    m = world.model
    want = {"yaw": arm.yaw_range, "pitch": arm.pitch_range, "elbow": arm.elbow_range}
    for side in ("r", "l"):
        for jn, rng in want.items():
            j = m.joint(f"{side}_{jn}").id
            if not np.allclose(m.jnt_range[j], rng):
                m.jnt_range[j] = rng


def _skills(robot: str) -> tuple[str, ...]:
    from ..sim.robots import get_robot

    return tuple(get_robot(robot).skills)


# --------------------------------------------------------------------------------------
# Building episodes
# --------------------------------------------------------------------------------------


def build_episodes(suite: str, split: str, n: int | None = None, data: str | None = None) -> list[EvalEpisode]:
    """The suite's episodes on ``split`` (deterministic). ``n``: VLN episodes, QUARD episodes per
    task, G1 trials per task. ``data``: a VLN-CE episode file (or folder) to use instead."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; known: {list(SUITES)}")
    n = DEFAULT_EPISODES[suite] if n is None else int(n)
    if n < 1:
        raise ValueError(f"episodes must be >= 1, got {n}")
    if suite in ("r2r", "rxr"):
        return _vln_episodes(suite, split, n, data)
    if data is not None:
        raise ValueError(f"--data applies to the r2r and rxr suites, not {suite}")
    if suite == "quard":
        from .quard import quard_episode, quard_plan

        out = []
        for task in QUARD_TASKS:
            for i in range(n):
                spec = quard_episode(task, split, i)
                out.append(EvalEpisode(spec.episode_id, "quard", split, spec, spec.max_steps, "go2", _skills("go2"),
                                       meta={"task": task}, plan=quard_plan(spec)))
        return out
    from .manipulation import G1_TASKS, g1_episode

    out = []
    for scenario, tasks in G1_TASKS.items():
        for task in tasks:
            for i in range(n):
                spec, plan, goal = g1_episode(scenario, task, split, i)
                out.append(EvalEpisode(spec.episode_id, "g1", split, spec, spec.max_steps, "g1", _skills("g1"),
                                       meta={"scenario": scenario, "task": task, "goal": goal}, plan=plan))
    return out


def vln_to_spec(ep: VLNEpisode, split: str, max_steps: int = VLN_MAX_STEPS):
    from ..sim.episode import EpisodeSpec
    from ..types import Pose2D

    seed = ep.scene_seed
    if seed is None:
        from .habitat_backend import HABITAT_MISSING

        raise ValueError(f"episode {ep.episode_id}: scene {ep.scene_id!r} is not a mobilevla scene; {HABITAT_MISSING}")
    scene_split = ep.scene_id.split("/")[1]
    return EpisodeSpec(
        episode_id=ep.episode_id, scene_seed=seed, robot=str(ep.info.get("robot", "go2")),
        split="train" if scene_split == "val_seen" else scene_split,
        start=Pose2D(ep.start_xyz[0], ep.start_xyz[1], ep.start_yaw), goal_xy=(ep.goal_xyz[0], ep.goal_xyz[1]),
        goal_radius_m=ep.goal_radius, instruction=ep.instruction, task="nav", max_steps=max_steps,
        scene_options=dict(ep.info.get("scene_options", {})),
        reference_path=[[round(p[0], 4), round(p[1], 4)] for p in ep.reference_path],
        # the object the instruction says the goal is next to: the expert turns to face it before it stops
        params={"goal_landmark": ep.info["goal_landmark"]} if ep.info.get("goal_landmark") else {},
    )


def generated_vln_episodes(suite: str, split: str, n: int, opt: Any = None, max_steps: int = VLN_MAX_STEPS,
                           offset: int = 0, id_prefix: str = "") -> list[EvalEpisode]:
    """Episodes ``offset .. offset + n - 1`` of a generated VLN suite (``vln_suite``) with the
    suite shape ``opt`` (``VLNSuiteOptions``; e.g. ``vln_suite.TINY``), as ``EvalEpisode``.
    Episode ``k`` is the same whatever ``n`` and ``offset`` are."""
    from .vln_suite import generate_vln_suite

    eps, gt = generate_vln_suite(suite, split, n, opt, offset=offset)
    out = []
    for e in eps:
        eid = f"{id_prefix}{e.episode_id}"
        spec = vln_to_spec(e, split, max_steps=max_steps)
        spec = replace(spec, episode_id=eid) if id_prefix else spec
        ref = gt.get(e.episode_id, {}).get("locations") or [sim_to_r2r(q) for q in e.reference_path]
        plan = [{"kind": "goto", "xy": spec.goal_xy, "tol": 0.4}, {"kind": "stop"}]
        out.append(EvalEpisode(eid, suite, split, spec, max_steps, spec.robot, _skills(spec.robot), reference=ref,
                               meta={"geodesic_distance": e.geodesic_distance}, plan=plan))
    return out


def _vln_episodes(suite: str, split: str, n: int, data: str | None) -> list[EvalEpisode]:
    if data is None:
        from .vln_suite import generate_vln_suite

        eps, gt = generate_vln_suite(suite, split, n)
    else:
        p = Path(data)
        if p.is_dir():
            ep_file, gt_file = find_split_files(p, suite, split)
        else:
            ep_file = p
            gt_file = p.with_name(p.name.replace(".json.gz", "_gt.json.gz"))
            gt_file = gt_file if gt_file.exists() else None
        eps = load_vlnce_episodes(ep_file, language="en" if suite == "rxr" else None)[:n]
        gt = load_vlnce_gt(gt_file) if gt_file is not None else {}
    out = []
    for e in eps:
        if e.scene_seed is None:  # a real MP3D episode: only the Habitat backend can run it
            from .habitat_backend import HABITAT_MISSING, habitat_available

            if not habitat_available():
                raise ValueError(f"episode {e.episode_id}: scene {e.scene_id!r} is not a mobilevla scene; {HABITAT_MISSING}")
            ref = gt.get(e.episode_id, {}).get("locations") if gt else None
            out.append(EvalEpisode(e.episode_id, suite, split, e, VLN_MAX_STEPS, HABITAT, ("stop",),
                                   reference=ref or [sim_to_r2r(p) for p in e.reference_path],
                                   meta={"geodesic_distance": e.geodesic_distance}))
            continue
        spec = vln_to_spec(e, split)
        ref = gt.get(e.episode_id, {}).get("locations") if gt else None
        if ref is None:
            ref = [sim_to_r2r(p) for p in e.reference_path]
        plan = [{"kind": "goto", "xy": spec.goal_xy, "tol": 0.4}, {"kind": "stop"}]
        out.append(EvalEpisode(e.episode_id, suite, split, spec, VLN_MAX_STEPS, spec.robot, _skills(spec.robot),
                               reference=ref, meta={"geodesic_distance": e.geodesic_distance}, plan=plan))
    return out


# --------------------------------------------------------------------------------------
# Scoring
# --------------------------------------------------------------------------------------


def score_episode(ep: EvalEpisode, infos: Sequence[dict[str, Any]], env: Any) -> dict[str, Any]:
    """Suite fields of an episode's log record (VLN: ``success``; QUARD: ``task``, ``success``;
    G1: ``scenario``, ``task``, ``nav_success``, ``manip_success``, ``success``, ``failure``)."""
    if ep.suite in ("r2r", "rxr"):
        last = infos[-1]
        return {"success": bool(last["stopped"] and last["geodesic_distance_m"] < SUCCESS_DISTANCE_M)}
    if ep.suite == "quard":
        from .quard import quard_goal

        goal = quard_goal(ep.spec)
        states = [_quard_state(i) for i in infos]
        if goal.task == "unload":
            ball = ep.spec.held_object
            p = env.body.object_pos(ball)
            s = states[-1]
            states[-1] = QuardState(s.x, s.y, s.yaw, s.gait, (float(p[0]), float(p[1])), infos[-1].get("held_object") == ball)
        ok, k = quard_success(goal, states)
        return {"task": goal.task, "success": ok, "success_step": k}
    from .g1_rules import evaluate_g1
    from .manipulation import goal_from_dict

    goal = goal_from_dict(ep.meta["goal"])
    trace = [_g1_step(i) for i in infos[1:]]
    p = env.body.object_pos(goal.target_id)
    res = evaluate_g1(goal, trace, (float(p[0]), float(p[1])))
    return {"scenario": goal.scenario, "task": goal.task, "nav_success": res.nav_success, "manip_success": res.manip_success,
            "success": res.full_success, "failure": res.failure, "stages_done": res.stages_done}


def _quard_state(info: dict[str, Any]) -> QuardState:
    p = info["pose"]
    gait = "crawl" if (info.get("skill") or {}).get("name") == "crawl" else "walk"
    return QuardState(p.x, p.y, p.yaw, gait)


def _g1_step(info: dict[str, Any]):
    from .g1_rules import G1Step

    p = info["pose"]
    sk = info.get("skill") or {}
    name = sk.get("name")
    manip = name in ("reach", "grasp", "lift", "place")
    obj = info.get("held_object") if name in ("grasp", "lift", "place") else sk.get("object")
    return G1Step(p.x, p.y, p.yaw, skill=name if manip and sk.get("done", True) else None, skill_ok=sk.get("ok"),
                  skill_object=obj, held_object=info.get("held_object"), collided=bool(info.get("collided")),
                  control_fault=bool(info.get("action_rejected")))
