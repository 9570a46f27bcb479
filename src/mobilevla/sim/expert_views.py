"""Extra views of a VLN episode's stop (``StopViews``) and its hard negatives (``DecoyViews``),
rendered after the expert's episode and saved beside its frames in the trajectory folder."""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..trajectory import ObjectInView, StepLabel
from ..types import Pose2D, TaskAction, executed_nav_command
from .episode import EpisodeSpec
from .expert_policy import ExpertPolicy
from .pathfollow import wrap


STOP_VIEWS_DIR = "stop_views"  # <trajectory>/stop_views/{rgb,depth,points}/NNNN.*


def _check_views(v) -> None:
    if v.n < 0 or not 0.0 < v.min_m < v.max_m:
        raise ValueError(f"{type(v).__name__} needs n >= 0 and 0 < min_m < max_m, got n={v.n}, min_m={v.min_m}, max_m={v.max_m}")


def _ring_point(rng: random.Random, target: tuple[float, float], r_obj: float, views) -> tuple[float, float]:
    """A point ``views.min_m``..``views.max_m`` from ``target`` (at least ``r_obj`` + 0.6 m)."""
    r = rng.uniform(min(max(views.min_m, r_obj + 0.6), views.max_m - 0.05), views.max_m)
    phi = rng.uniform(-math.pi, math.pi)
    return target[0] + r * math.cos(phi), target[1] + r * math.sin(phi)


def _facing_yaw(rng: random.Random, target: tuple[float, float], x: float, y: float, views) -> float:
    """A heading from (x, y) toward ``target``, to within 0.75 ``views.max_deg``."""
    return wrap(math.atan2(target[1] - y, target[0] - x) + math.radians(rng.uniform(-0.75, 0.75) * views.max_deg))


def _save_view(out: Path, folder: str, k: int, obs) -> None:
    """View ``k``'s frames into ``out/<folder>/{rgb,depth,points}/NNNN.*``."""
    from PIL import Image

    Image.fromarray(obs.rgb[-1]).save(out / folder / "rgb" / f"{k:04d}.png", compress_level=1)
    np.save(out / folder / "depth" / f"{k:04d}.npy", obs.depth[-1])
    np.save(out / folder / "points" / f"{k:04d}.npy", obs.points)


@dataclass
class StopViews:
    """Extra views of a VLN episode's final decision (ours): after the expert has stopped, the
    robot is placed at ``n`` other poses from which its stop rule holds too (the goal landmark in
    view, ``min_m``..``max_m`` away and within ``max_deg`` of straight ahead, the goal inside
    the success radius less ``margin_m``), and each view is saved with the label of a stop.
    In the data they are step samples with the final step's history: the same decision seen
    from several places, so that the stop has to be learned from what the camera shows."""

    n: int = 4
    min_m: float = 0.9  # from the landmark's centre (the expert's own stops see it about 1.1 m away)
    max_m: float = 2.0
    max_deg: float = 20.0
    margin_m: float = 0.5
    seed: int = 0

    def __post_init__(self):
        _check_views(self)


def record_stop_views(env, episode: EpisodeSpec, final: StepLabel, out: Path, views: StopViews) -> list[StepLabel]:
    """Render ``views.n`` stop views of ``episode`` (see ``StopViews``) into ``out/stop_views``;
    returns their labels (``step_index`` = the final step's). Fewer when no pose qualifies."""
    lm = episode.params.get("goal_landmark") if episode.task == "nav" else None
    if not lm or views.n == 0:
        return []
    obj = env.scene.object(lm)
    L = (float(obj.position[0]), float(obj.position[1]))
    r_obj = 0.5 * float(max(obj.size[0], obj.size[1]))
    rng = random.Random(f"stop-views-{views.seed}-{episode.episode_id}")
    for sub in ("rgb", "depth", "points"):
        (out / STOP_VIEWS_DIR / sub).mkdir(parents=True, exist_ok=True)
    labels: list[StepLabel] = []
    for _ in range(60 * views.n):
        if len(labels) == views.n:
            break
        x, y = _ring_point(rng, L, r_obj, views)
        if not env.navgrid.is_free((x, y)):
            continue
        geo = env.navgrid.geodesic_distance((x, y), env.goal_xy, connected=True)
        if not math.isfinite(geo) or geo > episode.goal_radius_m - views.margin_m:
            continue
        yaw = _facing_yaw(rng, L, x, y, views)
        try:
            obs, _ = env.reset(options={"episode": replace(episode, start=Pose2D(x, y, yaw))})
        except ValueError:  # inside an obstacle or outside the rooms
            continue
        seen = env.objects_in_view()
        if not any(o["object_id"] == lm and o["distance_m"] <= views.max_m and abs(math.degrees(o["bearing_rad"])) <= views.max_deg
                   for o in seen):
            continue
        _save_view(out, STOP_VIEWS_DIR, len(labels), obs)
        p = env.pose
        room = env.scene.room_at(p.x, p.y)
        labels.append(replace(
            final, pose=p, action=TaskAction.stop(), nav_action="stop", perturbed=False, skill=None,
            objects_in_view=[ObjectInView(**o) for o in seen], distance_to_goal_m=round(float(geo), 4),
            obstacle_ahead_m=round(env.world.grid.free_distance((p.x, p.y), p.yaw, 5.0), 3), room=room.type if room else None,
        ))
    return labels


def stop_view_frames(k: int) -> dict[str, str]:
    """Relative paths of stop view ``k``'s observation files inside a trajectory folder."""
    return {"rgb": f"{STOP_VIEWS_DIR}/rgb/{k:04d}.png", "depth": f"{STOP_VIEWS_DIR}/depth/{k:04d}.npy",
            "point": f"{STOP_VIEWS_DIR}/points/{k:04d}.npy"}


DECOY_VIEWS_DIR = "decoy_views"  # <trajectory>/decoy_views/{rgb,depth,points}/NNNN.*


@dataclass
class DecoyViews:
    """Hard negatives for the stop (ours): views of the episode's *other* objects, close and
    straight ahead as a stop view shows the goal, labelled with what the expert does there.
    After a successful VLN episode the robot is placed ``n`` times ``min_m``..``max_m`` from
    one of the non-goal objects near the reference path (within ``path_m`` of it; the object's
    own goal distance more than the success radius plus ``margin_m``), facing it (within
    ``max_deg``), with the goal landmark not close in view; a fresh expert planned from that
    pose gives the label (a move, never a stop). Each view takes the history of the trajectory
    step nearest to its pose (``step_index``). Without them every close object straight ahead in
    the data is the goal, and a policy learns to stop at whatever it faces."""

    n: int = 4
    min_m: float = 0.9
    max_m: float = 2.0
    max_deg: float = 20.0
    margin_m: float = 1.0
    path_m: float = 3.0
    seed: int = 0

    def __post_init__(self):
        _check_views(self)


def record_decoy_views(env, episode: EpisodeSpec, labels: list[StepLabel], positions, reference_path, out: Path,
                       views: DecoyViews, visible_stop_m: float | None = None, face_turn_frac: float = 1.0) -> list[StepLabel]:
    """Render ``views.n`` decoy views of ``episode`` (see ``DecoyViews``) into ``out/decoy_views``;
    ``labels`` / ``positions`` are the expert trajectory's (``positions[k]`` the pose before
    ``labels[k]``). Returns the views' labels; fewer when no pose qualifies."""
    lm = episode.params.get("goal_landmark") if episode.task == "nav" else None
    anchors = [k for k, lab in enumerate(labels) if not lab.perturbed and lab.action.behavior != "stop"]
    if not lm or views.n == 0 or not anchors or not reference_path:
        return []
    g = env.navgrid
    ref = np.asarray(reference_path, dtype=float)  # [P, 2]
    decoys = []
    for o in env.scene.objects:
        if o.object_id == lm or o.kind == "bar":
            continue
        xy = (float(o.position[0]), float(o.position[1]))
        if float(np.min(np.hypot(ref[:, 0] - xy[0], ref[:, 1] - xy[1]))) > views.path_m:
            continue
        geo = g.geodesic_distance(g.nearest_free(xy), env.goal_xy, connected=True)
        if math.isfinite(geo) and geo <= episode.goal_radius_m + views.margin_m:
            continue  # stopping there would succeed, or nearly
        decoys.append(o)
    if not decoys:
        return []
    rng = random.Random(f"decoy-views-{views.seed}-{episode.episode_id}")
    for sub in ("rgb", "depth", "points"):
        (out / DECOY_VIEWS_DIR / sub).mkdir(parents=True, exist_ok=True)
    pos = np.asarray([[p[0], p[1]] for p in positions[: len(labels)]], dtype=float)  # [T, 2]
    cfg = env.config
    out_labels: list[StepLabel] = []
    for _ in range(60 * views.n):
        if len(out_labels) == views.n:
            break
        o = rng.choice(decoys)
        L = (float(o.position[0]), float(o.position[1]))
        r_obj = 0.5 * float(max(o.size[0], o.size[1]))
        x, y = _ring_point(rng, L, r_obj, views)
        if not g.is_free((x, y)):
            continue
        geo = g.geodesic_distance((x, y), env.goal_xy, connected=True)
        if not math.isfinite(geo) or geo <= episode.goal_radius_m + views.margin_m:
            continue
        yaw = _facing_yaw(rng, L, x, y, views)
        try:
            obs, info = env.reset(options={"episode": replace(episode, start=Pose2D(x, y, yaw))})
        except ValueError:  # inside an obstacle or outside the rooms
            continue
        seen = env.objects_in_view()
        if not any(s["object_id"] == o.object_id and s["distance_m"] <= views.max_m and abs(math.degrees(s["bearing_rad"])) <= views.max_deg
                   for s in seen):
            continue
        if any(s["object_id"] == lm and s["distance_m"] <= max(views.max_m, visible_stop_m or 0.0) for s in seen):
            continue  # the goal itself close in view: not a decoy
        expert = ExpertPolicy(env, visible_stop_m=visible_stop_m, face_turn_frac=face_turn_frac)
        expert.reset()
        j = min(anchors, key=lambda k: float(np.hypot(*(pos[k] - (x, y)))))
        action, label = expert.act({**info, "step": labels[j].step_index})
        if action.behavior == "stop":
            continue
        _save_view(out, DECOY_VIEWS_DIR, len(out_labels), obs)
        before = env.pose
        _, _, _, _, info = env.step(action)
        label.step_index = labels[j].step_index
        label.nav_action = executed_nav_command(before, env.pose, info["action"]["behavior"], cfg.forward_step_m, cfg.turn_step_deg).text()
        out_labels.append(label)
    return out_labels


def decoy_view_frames(k: int) -> dict[str, str]:
    """Relative paths of decoy view ``k``'s observation files inside a trajectory folder."""
    return {"rgb": f"{DECOY_VIEWS_DIR}/rgb/{k:04d}.png", "depth": f"{DECOY_VIEWS_DIR}/depth/{k:04d}.npy",
            "point": f"{DECOY_VIEWS_DIR}/points/{k:04d}.npy"}


__all__ = ["StopViews", "record_stop_views", "stop_view_frames", "STOP_VIEWS_DIR", "DecoyViews", "record_decoy_views",
           "decoy_view_frames", "DECOY_VIEWS_DIR"]
