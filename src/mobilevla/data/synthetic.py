"""Small labelled trajectories written without the simulator (for tests, benchmarks, examples).

``write_corridor_trajectory`` lays out a straight-corridor-then-turn route with a few objects,
labels every step as the simulator's expert would (action, nav action, objects in view with
bearing and distance, progress, next turn, free distance ahead) and writes real files: PNG
frames, float32 depth in metres and float32 point clouds.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..trajectory import ObjectInView, StepLabel, Trajectory, frame_paths
from ..types import Pose2D, TaskAction

_OBJECTS = [("obj-chair", "chair", "red", "living room", 2.0, 0.6), ("obj-sofa", "sofa", "blue", "living room", 3.5, -0.8),
            ("obj-table", "table", "brown", "kitchen", 4.5, 2.0), ("obj-fridge", "refrigerator", "white", "kitchen", 5.5, 3.5)]


def write_corridor_trajectory(
    folder: str | Path,
    episode_id: str = "ep0",
    *,
    split: str = "train",
    suite: str = "r2r",
    embodiment: str = "go2",
    forward_steps: int = 8,
    turn_steps: int = 4,
    final_steps: int = 4,
    image_size: int = 32,
    seed: int = 0,
) -> Trajectory:
    """Forward ``forward_steps`` x 25 cm, turn left ``turn_steps`` x 15 deg, forward again, stop."""
    rng = np.random.default_rng(seed)
    folder = Path(folder)
    for sub in ("rgb", "depth", "points"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    kinds = ["forward"] * forward_steps + ["left"] * turn_steps + ["forward"] * final_steps + ["stop"]
    total_m = 0.25 * (forward_steps + final_steps)
    x, y, yaw, walked = 0.0, 0.0, 0.0, 0.0
    steps = []
    for i, kind in enumerate(kinds):
        pose = Pose2D(round(x, 3), round(y, 3), round(yaw, 4))
        if kind == "forward":
            action, nav = TaskAction(0.5, 0.0, 0.0), "move forward 25 cm"
        elif kind == "left":
            action, nav = TaskAction(0.0, 0.0, math.radians(15) / 0.25), "turn left 15 degrees"
        else:
            action, nav = TaskAction.stop(), "stop"
        objs = []
        for oid, cat, color, room, ox, oy in _OBJECTS:
            dx, dy = ox - x, oy - y
            bearing = math.atan2(dy, dx) - yaw
            bearing = (bearing + math.pi) % (2 * math.pi) - math.pi
            dist = math.hypot(dx, dy)
            if abs(bearing) < math.radians(60) and dist < 6.0:
                objs.append(ObjectInView(oid, cat, color, room, round(bearing, 3), round(dist, 2)))
        turning_done = i >= forward_steps + turn_steps
        steps.append(StepLabel(
            step_index=i, pose=pose, action=action, nav_action=nav, objects_in_view=objs,
            progress=round(walked / total_m, 3), distance_to_goal_m=round(total_m - walked, 2),
            next_turn=None if turning_done else "left",
            next_turn_distance_m=None if turning_done else round(max(0.0, 0.25 * forward_steps - walked), 2),
            obstacle_ahead_m=round(2.5 + 0.25 * (len(kinds) - i) % 1.0, 2) if kind != "stop" else 0.4,
            room="living room" if i < forward_steps else "kitchen",
        ))
        _write_frames(folder, i, image_size, rng)
        if kind == "forward":
            x += 0.25 * math.cos(yaw)
            y += 0.25 * math.sin(yaw)
            walked += 0.25
        elif kind == "left":
            yaw += math.radians(15)
    traj = Trajectory(
        episode_id=episode_id, split=split, embodiment=embodiment,
        instruction="Walk past the red chair, turn left into the kitchen and stop by the table.",
        scene_id=f"synthetic-{seed}", suite=suite, steps=steps, success=True, goal_description="the table in the kitchen",
        source="synthetic", extras={"semantic_map": [{"category": c, "color": col, "room": r} for _, c, col, r, _, _ in _OBJECTS]},
    )
    traj.save(folder)
    return traj


def _write_frames(folder: Path, i: int, size: int, rng: np.random.Generator) -> None:
    from PIL import Image

    p = frame_paths(i)
    img = (rng.integers(0, 255, (size, size, 3))).astype(np.uint8)
    Image.fromarray(img).save(folder / p["rgb"])
    np.save(folder / p["depth"], rng.uniform(0.3, 5.0, (size, size)).astype(np.float32))
    np.save(folder / p["point"], rng.uniform(-2, 2, (64, 3)).astype(np.float32))
