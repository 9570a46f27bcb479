"""Importers: other people's data into our formats.

* ``import_authors_jsonl``: the authors' MobileVLA-CoT JSONL (reference.md section 2) into a
  self-contained dataset folder (observation files copied, provenance added), unchanged otherwise.
* ``import_r2r_ce``: R2R-CE / RxR-CE episodes with their ``_gt`` file (actions, locations) and
  frames rendered elsewhere (``FRAMES/<episode_id>/rgb/0000.png``) into trajectory folders.
* ``import_quard_log``: a simple QUARD-style step log into trajectory folders. One JSON object
  per line: ``{"episode_id", "instruction", "step", "rgb": "frames/e1_000.png", "velocity":
  [vx, vy, omega], "behavior": "locomotion"}`` plus optional ``split`` (default train),
  ``task``, ``depth`` (a ``.npy``), ``success``, ``objects`` (``[{category, color,
  bearing_deg, distance_m}]``), ``obstacle_ahead_m``, ``distance_to_goal_m``. Paths are
  relative to the log's folder.

Trajectory folders are then annotated with ``mobilevla data generate --trajectories``.
Every output path is built from safe names (``data.safepath``: an episode id such as
``/../../x`` becomes ``x-<hash>``) and checked to lie under ``--out`` before it is written.
"""

from __future__ import annotations

import gzip
import json
import math
import os
import shutil
from pathlib import Path
from typing import Any

from ..io import iter_jsonl, iter_jsonl_lines, parse_json_line
from ..schema import MODALITIES, CoTRecord, resolve_path, validate_record, write_records
from ..trajectory import ObjectInView, StepLabel, Trajectory, frame_paths
from ..types import BehaviorVocab, Pose2D, TaskAction
from .safepath import safe_name, safe_relpath, under


def _copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        if dst.exists():
            dst.unlink()
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def import_authors_jsonl(path: str | os.PathLike, out_dir: str | os.PathLike, *, root: str | None = None,
                         train_only: bool = False, vocab: BehaviorVocab | None = None) -> tuple[int, list[str]]:
    """Copy valid records and their files to ``OUT/mobilevla_cot.jsonl`` + ``OUT/obs/``.

    Returns ``(records written, problems)``; each problem is ``FILE:LINE: field: message`` and
    its record is skipped.
    """
    vocab = vocab or BehaviorVocab()
    path, out = Path(path), Path(out_dir)
    base = Path(root) if root else path.parent
    records, problems = [], []
    for n, line in iter_jsonl_lines(path):
        try:
            obj = parse_json_line(f"{path}:{n}: json", line)
        except ValueError as e:
            problems.append(str(e))
            continue
        errs = validate_record(obj, vocab=vocab)
        if errs:
            problems.extend(f"{path}:{n}: {f}: {m}" for f, m in errs)
            continue
        if train_only and obj["split"] != "train":
            continue
        obs, missing = {}, None
        for mod in MODALITIES:
            spec = obj["observation"].get(mod)
            if spec is None:
                continue
            rels = [spec["features"]] if "features" in spec else list(spec["paths"])
            new = []
            for rel in rels:
                src = resolve_path(rel, path.parent, base)
                if not src.exists():
                    missing = f"{path}:{n}: observation.{mod}: file not found: {src}"
                    break
                dst_rel = (f"obs/authors/{safe_relpath(rel)}" if not Path(rel).is_absolute()
                           else f"obs/authors/abs/{safe_name(src.name)}")
                _copy(src, under(out, out / dst_rel))
                new.append(dst_rel)
            if missing:
                break
            obs[mod] = {"features": new[0]} if "features" in spec else {"paths": new}
        if missing:
            problems.append(missing)
            continue
        rec = CoTRecord.from_dict(obj, default_id=f"{path.name}:{n}")
        rec.observation = obs
        rec.provenance = dict(rec.provenance, source="authors-jsonl", imported_from=f"{path}:{n}")
        records.append(rec)
    write_records(out / "mobilevla_cot.jsonl", records)
    return len(records), problems


def _load_json(path: Path) -> Any:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", encoding="utf-8") as fh:
        return json.load(fh)


_VLNCE_NAV = {0: "stop", 1: "move forward 25 cm", 2: "turn left 15 degrees", 3: "turn right 15 degrees"}


def import_r2r_ce(episodes_file: str | os.PathLike, gt_file: str | os.PathLike, frames_dir: str | os.PathLike,
                  out_dir: str | os.PathLike, *, split: str | None = None, embodiment: str = "go2",
                  control_period_s: float = 1.0, suite: str = "r2r") -> list[Path]:
    """One trajectory folder per episode that has frames; labels come from the gt actions.

    Positions are R2R's (x, y up, z): the planar pose is ``(x, -z)``. Velocities are the VLN-CE
    primitives spread over ``control_period_s`` (25 cm forward, 15 degree turns).
    """
    episodes_file, frames = Path(episodes_file), Path(frames_dir)
    data = _load_json(episodes_file)
    gt = _load_json(Path(gt_file))
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        raise ValueError(f"{episodes_file}: episodes: expected an object with an 'episodes' list")
    split = split or episodes_file.name.split(".")[0].split("_")[0]
    out = Path(out_dir)
    written = []
    for k, ep in enumerate(data["episodes"]):
        where = f"{episodes_file}: episodes[{k}]"
        try:
            eid = str(ep["episode_id"])
            text = ep["instruction"]["instruction_text"]
        except (KeyError, TypeError) as e:
            raise ValueError(f"{where}: missing field {e}") from None
        g = gt.get(eid)
        if g is None:
            raise ValueError(f"{gt_file}: no entry for episode {eid}")
        actions, locs = g.get("actions"), g.get("locations")
        if not isinstance(actions, list) or not isinstance(locs, list) or not locs:
            raise ValueError(f"{gt_file}: {eid}: needs 'actions' and 'locations' lists")
        src = frames / eid
        if not (src / "rgb" / "0000.png").exists():
            continue  # no frames rendered for this episode
        folder = under(out, out / safe_name(f"{suite}-{eid}"))
        steps, yaw = [], 0.0
        q = ep.get("start_rotation")
        if isinstance(q, list) and len(q) == 4:
            x_, y_, z_, w_ = q  # rotation about the y (up) axis
            yaw = 2 * math.atan2(y_, w_)
        dists = [0.0]
        for a, b in zip(locs, locs[1:]):
            dists.append(dists[-1] + math.hypot(b[0] - a[0], b[2] - a[2]))
        total = dists[-1] or 1.0
        goal = locs[-1]
        for i, act in enumerate(actions):
            loc = locs[min(i, len(locs) - 1)]
            nav = _VLNCE_NAV.get(int(act))
            if nav is None:
                raise ValueError(f"{gt_file}: {eid}: actions[{i}]: unknown VLN-CE action {act!r}")
            v = {0: (0.0, 0.0), 1: (0.25 / control_period_s, 0.0), 2: (0.0, math.radians(15) / control_period_s),
                 3: (0.0, -math.radians(15) / control_period_s)}[int(act)]
            steps.append(StepLabel(
                step_index=i, pose=Pose2D(float(loc[0]), -float(loc[2]), round(yaw, 4)),
                action=TaskAction(v[0], 0.0, v[1], "stop" if act == 0 else "locomotion"), nav_action=nav,
                progress=round(dists[min(i, len(dists) - 1)] / total, 3),
                distance_to_goal_m=round(math.hypot(goal[0] - loc[0], goal[2] - loc[2]), 2),
            ))
            yaw += {2: math.radians(15), 3: -math.radians(15)}.get(int(act), 0.0)
            for mod in ("rgb", "depth"):
                rel = frame_paths(i)[mod]
                if (src / rel).exists():
                    _copy(src / rel, folder / rel)
        Trajectory(episode_id=eid, split=split, embodiment=embodiment, instruction=text, scene_id=str(ep.get("scene_id", "")),
                   suite=suite, steps=steps, success=bool(actions and actions[-1] == 0), source="r2r-ce",
                   extras={"trajectory_id": ep.get("trajectory_id")}).save(folder)
        written.append(folder)
    return written


def import_quard_log(path: str | os.PathLike, out_dir: str | os.PathLike, *, embodiment: str = "go2") -> list[Path]:
    """Group a step log by episode and write one trajectory folder each (suite ``quard``)."""
    from PIL import Image
    import numpy as np

    path, out = Path(path), Path(out_dir)
    eps: dict[str, list[tuple[str, dict]]] = {}
    for where, d in iter_jsonl(path):
        for key in ("episode_id", "instruction", "step", "rgb", "velocity"):
            if key not in d:
                raise ValueError(f"{where}: {key}: missing")
        vel = d["velocity"]
        if not (isinstance(vel, list) and len(vel) == 3 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vel)):
            raise ValueError(f"{where}: velocity: must be 3 numbers [vx, vy, omega]")
        eps.setdefault(str(d["episode_id"]), []).append((where, d))
    written = []
    for eid, rows in eps.items():
        rows.sort(key=lambda r: int(r[1]["step"]))
        folder = under(out, out / safe_name(f"quard-{eid}"))
        steps = []
        for i, (where, d) in enumerate(rows):
            src = path.parent / d["rgb"]
            if not src.exists():
                raise ValueError(f"{where}: rgb: file not found: {src}")
            dst = folder / frame_paths(i)["rgb"]
            dst.parent.mkdir(parents=True, exist_ok=True)
            if src.suffix.lower() == ".png":
                _copy(src, dst)
            else:
                with Image.open(src) as im:
                    im.convert("RGB").save(dst)
            if d.get("depth"):
                dsrc = path.parent / d["depth"]
                if not dsrc.exists():
                    raise ValueError(f"{where}: depth: file not found: {dsrc}")
                ddst = folder / frame_paths(i)["depth"]
                ddst.parent.mkdir(parents=True, exist_ok=True)
                np.save(ddst, np.load(dsrc, allow_pickle=False).astype(np.float32))
            objs = [ObjectInView(f"o{j}", str(o["category"]), str(o.get("color", "")), str(o.get("room", "")),
                                 math.radians(float(o.get("bearing_deg", 0.0))), float(o.get("distance_m", 0.0)))
                    for j, o in enumerate(d.get("objects") or [])]
            steps.append(StepLabel(
                step_index=i, pose=Pose2D(*[float(v) for v in d.get("pose", [0.0, 0.0, 0.0])]),
                action=TaskAction(float(d["velocity"][0]), float(d["velocity"][1]), float(d["velocity"][2]), str(d.get("behavior", "locomotion"))),
                objects_in_view=objs, progress=float(d.get("progress", i / max(1, len(rows) - 1))),
                distance_to_goal_m=float(d.get("distance_to_goal_m", 0.0)),
                obstacle_ahead_m=d.get("obstacle_ahead_m"),
            ))
        first = rows[0][1]
        Trajectory(episode_id=eid, split=str(first.get("split", "train")), embodiment=embodiment, instruction=str(first["instruction"]),
                   scene_id=str(first.get("scene_id", "")), suite="quard", steps=steps, success=bool(rows[-1][1].get("success", False)),
                   goal_description=str(first.get("task", "")), source="quard-log").save(folder)
        written.append(folder)
    return written
