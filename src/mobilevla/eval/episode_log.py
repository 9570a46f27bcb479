"""Per-episode JSONL logs (design.md section 4) and ground-truth files: read, write, append.

One log line per episode::

    {"episode_id": str, "positions": [[x, y, z], ...], "geodesic_distances": [d0, ...],
     "stopped": bool, ...extra fields}

``positions`` use the R2R-CE convention (y up; ``mobilevla.tasks.vln.sim_to_r2r``), one
entry per step with the reset position first. The runner adds ``suite``, ``split``,
``task``, ``success``, ``actions`` (``TaskAction.to_dict()`` per step), ``step_ms``,
``reasoning`` (optional text per step) and suite-specific fields (QUARD ``task``; G1
``scenario``, ``nav_success``, ``manip_success``, ``failure``).
"""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path
from typing import Any, Iterator


def read_jsonl(path: str | os.PathLike) -> list[tuple[str, dict[str, Any]]]:
    """``[(where, record)]`` with ``where`` = ``FILE:LINE``; blank lines skipped; bad JSON raises."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such log file")
    out = []
    with open(path, encoding="utf-8") as fh:
        for i, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            where = f"{path}:{i}"
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{where}: not valid JSON: {e.msg} (column {e.colno})") from None
            out.append((where, rec))
    return out


def iter_logged_ids(path: str | os.PathLike) -> Iterator[str]:
    """Episode ids already in a log (a torn last line from an interrupted run is ignored)."""
    path = Path(path)
    if not path.exists():
        return
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict) and "episode_id" in rec:
                yield str(rec["episode_id"])


def append_jsonl(path: str | os.PathLike, record: dict[str, Any]) -> None:
    """Append one record as a single line and flush it to disk."""
    line = json.dumps(record, allow_nan=False, separators=(",", ":")) + "\n"
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(line)
        fh.flush()
        os.fsync(fh.fileno())


def read_json_any(path: str | os.PathLike) -> Any:
    """Read ``.json`` or ``.json.gz`` (detected by the gzip magic, not the name)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    raw = path.read_bytes()
    if raw[:2] == b"\x1f\x8b":
        raw = gzip.decompress(raw)
    try:
        return json.loads(raw.decode("utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}:{e.lineno}: not valid JSON: {e.msg} (column {e.colno})") from None


def write_json_any(path: str | os.PathLike, obj: Any) -> Path:
    """Write JSON, gzipped when the name ends in ``.gz`` (atomically: temporary file, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = json.dumps(obj, allow_nan=False, separators=(",", ":")).encode("utf-8")
    if path.name.endswith(".gz"):
        data = gzip.compress(data, compresslevel=6, mtime=0)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path
