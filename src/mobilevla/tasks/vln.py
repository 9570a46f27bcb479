"""R2R-CE / RxR-CE episodes: the coordinate convention, the file formats, and a loader for the
real files.

Coordinates
-----------
The simulator's world is MuJoCo's: right-handed, **z up**. R2R-CE (Habitat) files are
right-handed, **y up**, and an agent at identity rotation faces -z. The conversion used in
every file and log of this project is::

    sim (x, y, z)  ->  r2r (x, z, -y)          r2r (X, Y, Z)  ->  sim (X, -Z, Y)

(a proper rotation: +90 degrees about x). A sim heading ``yaw`` (counter-clockwise from +x,
about z) is the Habitat rotation ``theta = yaw - pi/2`` about +y, stored as the quaternion
``[0, sin(theta/2), 0, cos(theta/2)]`` (x, y, z, w). Metres stay metres.

Files (reference.md section 3)
------------------------------
``{split}.json.gz``: ``{"episodes": [...], "instruction_vocab": {...}}``;
``{split}_gt.json.gz``: ``{episode_id: {"actions", "forward_steps", "locations"}}``.
RxR-CE names them ``{split}_guide.json.gz`` / ``{split}_guide_gt.json.gz`` and has no
``instruction_vocab`` (its instructions carry ``language``, ``instruction_id``...).
Generated episodes put their scene seed in ``scene_id`` (``mobilevla/<split>/<seed>``) and
their extras in ``info`` (which VLN-CE leaves free), so the files stay loadable by VLN-CE.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from ..io import read_json_any, write_json_any

SPLITS = ("train", "val_seen", "val_unseen")
SUCCESS_RADIUS_M = 3.0
MOBILEVLA_SCENE = re.compile(r"^mobilevla/(?P<split>[a-z_]+)/(?P<seed>\d+)$")


# --------------------------------------------------------------------------------------
# Coordinates
# --------------------------------------------------------------------------------------


def sim_to_r2r(p: Sequence[float]) -> list[float]:
    """sim (x, y, z), z up -> R2R-CE (x, y, z), y up: ``(x, z, -y)``. A 2-D point is on the floor."""
    x, y = float(p[0]), float(p[1])
    z = float(p[2]) if len(p) > 2 else 0.0
    return [x, z, -y]


def r2r_to_sim(p: Sequence[float]) -> list[float]:
    """R2R-CE (X, Y, Z), y up -> sim (X, -Z, Y), z up."""
    return [float(p[0]), -float(p[2]), float(p[1])]


def yaw_to_r2r_rotation(yaw: float) -> list[float]:
    """Sim yaw (about z, from +x) -> Habitat quaternion [x, y, z, w] about +y."""
    theta = yaw - math.pi / 2
    return [0.0, math.sin(theta / 2), 0.0, math.cos(theta / 2)]


def r2r_rotation_to_yaw(q: Sequence[float]) -> float:
    """Habitat quaternion [x, y, z, w] -> sim yaw. Only the rotation about the up axis is kept."""
    x, y, z, w = map(float, q)
    # heading of the rotated forward vector (0, 0, -1), projected on the floor
    fx = -(2 * (x * z + w * y))
    fz = -(1 - 2 * (x * x + y * y))
    # r2r (fx, ., fz) -> sim (fx, -fz)
    return math.atan2(-fz, fx)


# --------------------------------------------------------------------------------------
# Episodes
# --------------------------------------------------------------------------------------


@dataclass
class VLNEpisode:
    """One VLN episode in the **sim frame** (z up), whichever file it came from."""

    episode_id: str
    scene_id: str
    start_xyz: tuple[float, float, float]
    start_yaw: float
    goal_xyz: tuple[float, float, float]
    instruction: str
    reference_path: list[tuple[float, float, float]]
    geodesic_distance: float | None = None
    goal_radius: float = SUCCESS_RADIUS_M
    trajectory_id: int = 0
    info: dict[str, Any] = field(default_factory=dict)
    instruction_extra: dict[str, Any] = field(default_factory=dict)  # RxR: language, instruction_id, ...

    @property
    def scene_seed(self) -> int | None:
        m = MOBILEVLA_SCENE.match(self.scene_id)
        return int(m.group("seed")) if m else None

    def to_r2r(self, vocab: dict[str, int] | None = None) -> dict[str, Any]:
        """The R2R-CE episode dict (y up)."""
        instr: dict[str, Any] = {"instruction_text": self.instruction}
        if vocab is not None:
            instr["instruction_tokens"] = [vocab.get(w, 1) for w in tokenize(self.instruction)]
        instr.update(self.instruction_extra)
        info = {"geodesic_distance": self.geodesic_distance}
        info.update(self.info)
        return {
            "episode_id": _id_for_file(self.episode_id),
            "trajectory_id": self.trajectory_id,
            "scene_id": self.scene_id,
            "start_position": sim_to_r2r(self.start_xyz),
            "start_rotation": yaw_to_r2r_rotation(self.start_yaw),
            "info": info,
            "goals": [{"position": sim_to_r2r(self.goal_xyz), "radius": self.goal_radius}],
            "instruction": instr,
            "reference_path": [sim_to_r2r(p) for p in self.reference_path],
        }


def _id_for_file(eid: str) -> int | str:
    return int(eid) if eid.isdigit() else eid


def tokenize(text: str) -> list[str]:
    return re.findall(r"[a-z0-9']+|[.,!?;]", text.lower())


def build_vocab(texts: Sequence[str]) -> dict[str, Any]:
    """An ``instruction_vocab`` in the R2R-CE layout (PAD 0, UNK 1, then words sorted)."""
    words = sorted({w for t in texts for w in tokenize(t)})
    itos = ["<PAD>", "<UNK>"] + words
    stoi = {w: i for i, w in enumerate(itos)}
    return {"word_list": itos, "word2idx_dict": stoi, "itos": itos, "stoi": stoi,
            "num_vocab": len(itos), "UNK_INDEX": 1, "PAD_INDEX": 0}


# --------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------


def split_file_names(suite: str, split: str) -> tuple[str, str]:
    """(episodes file, gt file) names of one split: R2R-CE ``{split}``, RxR-CE ``{split}_guide``."""
    if suite not in ("r2r", "rxr"):
        raise ValueError(f"VLN suite must be r2r or rxr, got {suite!r}")
    stem = split if suite == "r2r" else f"{split}_guide"
    return f"{stem}.json.gz", f"{stem}_gt.json.gz"


def write_vlnce_split(
    folder: str | os.PathLike,
    suite: str,
    split: str,
    episodes: Sequence[VLNEpisode],
    gt: dict[str, dict[str, Any]],
) -> tuple[Path, Path]:
    """Write ``folder/{split}/{split}[_guide].json.gz`` and its ``_gt`` file (VLN-CE layout)."""
    ep_name, gt_name = split_file_names(suite, split)
    root = Path(folder) / split
    body: dict[str, Any] = {}
    if suite == "r2r":
        vocab = build_vocab([e.instruction for e in episodes])
        body = {"episodes": [e.to_r2r(vocab["stoi"]) for e in episodes], "instruction_vocab": vocab}
    else:
        body = {"episodes": [e.to_r2r(None) for e in episodes]}
    missing = [e.episode_id for e in episodes if e.episode_id not in gt]
    if missing:
        raise ValueError(f"gt has no entry for episodes {missing[:5]}")
    a = write_json_any(root / ep_name, body)
    b = write_json_any(root / gt_name, {e.episode_id: gt[e.episode_id] for e in episodes})
    return a, b


# --------------------------------------------------------------------------------------
# Reading (real R2R-CE / RxR-CE files and ours)
# --------------------------------------------------------------------------------------


class VLNFileError(ValueError):
    """A malformed episode file; the message names the file, the episode and the field."""


def _vec(v: Any, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)) or len(v) != n or not all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v
    ):
        raise VLNFileError(f"{where}: must be {n} finite numbers, got {v!r}"[:300])
    return tuple(float(x) for x in v)


def parse_episode(d: Any, where: str) -> VLNEpisode:
    """One R2R-CE/RxR-CE episode dict (y up) -> ``VLNEpisode`` (sim frame)."""
    if not isinstance(d, dict):
        raise VLNFileError(f"{where}: an episode must be an object")
    for key in ("episode_id", "scene_id", "start_position", "start_rotation", "goals", "instruction"):
        if key not in d:
            raise VLNFileError(f"{where}: {key}: missing")
    eid = str(d["episode_id"])
    where = f"{where} (episode_id {eid})"
    start = _vec(d["start_position"], 3, f"{where}: start_position")
    rot = _vec(d["start_rotation"], 4, f"{where}: start_rotation")
    goals = d["goals"]
    if not isinstance(goals, list) or not goals:
        raise VLNFileError(f"{where}: goals: must be a non-empty list")
    if not isinstance(goals[0], dict) or "position" not in goals[0]:
        raise VLNFileError(f"{where}: goals[0].position: missing")
    goal = _vec(goals[0]["position"], 3, f"{where}: goals[0].position")
    radius = goals[0].get("radius", SUCCESS_RADIUS_M)
    radius = SUCCESS_RADIUS_M if radius is None else float(radius)
    instr = d["instruction"]
    if not isinstance(instr, dict) or not isinstance(instr.get("instruction_text"), str):
        raise VLNFileError(f"{where}: instruction.instruction_text: missing or not a string")
    if not instr["instruction_text"].strip():
        raise VLNFileError(f"{where}: instruction.instruction_text: empty")
    ref = d.get("reference_path") or [list(start), list(goal)]
    if not isinstance(ref, list):
        raise VLNFileError(f"{where}: reference_path: must be a list of [x, y, z]")
    ref_pts = [_vec(p, 3, f"{where}: reference_path[{k}]") for k, p in enumerate(ref)]
    info = dict(d.get("info") or {})
    geo = info.pop("geodesic_distance", None)
    extra = {k: v for k, v in instr.items() if k not in ("instruction_text", "instruction_tokens")}
    return VLNEpisode(
        episode_id=eid,
        scene_id=str(d["scene_id"]),
        start_xyz=tuple(r2r_to_sim(start)),
        start_yaw=r2r_rotation_to_yaw(rot),
        goal_xyz=tuple(r2r_to_sim(goal)),
        instruction=instr["instruction_text"],
        reference_path=[tuple(r2r_to_sim(p)) for p in ref_pts],
        geodesic_distance=None if geo is None else float(geo),
        goal_radius=radius,
        trajectory_id=int(d.get("trajectory_id", 0) or 0),
        info=info,
        instruction_extra=extra,
    )


def load_vlnce_episodes(path: str | os.PathLike, language: str | None = None) -> list[VLNEpisode]:
    """Episodes of a real (or generated) R2R-CE / RxR-CE ``.json.gz`` file, in the sim frame.

    ``language`` keeps RxR-CE episodes whose ``instruction.language`` starts with it (e.g. "en").
    """
    data = read_json_any(path)
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        raise VLNFileError(f"{path}: episodes: missing (expected {{'episodes': [...]}})")
    eps = [parse_episode(d, f"{path}: episodes[{i}]") for i, d in enumerate(data["episodes"])]
    if language is not None:
        eps = [e for e in eps if str(e.instruction_extra.get("language", "")).startswith(language)]
    return eps


def load_vlnce_gt(path: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """The ``_gt`` file: ``{episode_id: {"locations": [[x, y, z], ...], ...}}`` (y up, unchanged)."""
    data = read_json_any(path)
    if not isinstance(data, dict):
        raise VLNFileError(f"{path}: must be an object mapping episode ids to {{locations: [...]}}")
    for eid, entry in data.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("locations"), list) or not entry["locations"]:
            raise VLNFileError(f"{path}: [{eid!r}].locations: missing or empty")
        _vec(entry["locations"][0], 3, f"{path}: [{eid!r}].locations[0]")
    return data


def find_split_files(root: str | os.PathLike, suite: str, split: str) -> tuple[Path, Path | None]:
    """Locate a split's files under a VLN-CE data folder (``root/{split}/...`` or ``root/...``).

    For RxR-CE the guide files are used. The gt file may be absent (``None``).
    """
    ep_name, gt_name = split_file_names(suite, split)
    root = Path(root)
    for base in (root / split, root):
        if (base / ep_name).exists():
            g = base / gt_name
            return base / ep_name, (g if g.exists() else None)
    raise FileNotFoundError(f"{root}: no {ep_name} in {root / split} or {root}")


def gt_entry(poses_sim: Sequence[Sequence[float]], actions: Sequence[int]) -> dict[str, Any]:
    """A ``_gt`` entry from sim-frame poses ``(x, y, yaw)`` and VLN-CE action ids."""
    return {
        "actions": [int(a) for a in actions],
        "forward_steps": int(sum(1 for a in actions if a == 1)),
        "locations": [sim_to_r2r((p[0], p[1], 0.0)) for p in poses_sim],
    }
