"""Generic file I/O shared by every layer: JSONL, ``.json`` / ``.json.gz`` and atomic writes.

One JSONL reader for the whole package. Each record comes with ``where`` = ``FILE:LINE``, and
a line that is not valid JSON raises ``ValueError("FILE:LINE: not valid JSON: ...")`` unless
the caller asks to skip it (``skip_bad=True``: a torn last line left by an interrupted writer,
a journal that tolerates partial lines). Blank lines are skipped everywhere.

Writes are atomic (a temporary file beside the target, then ``os.replace``), so a reader never
sees half a file; ``append_jsonl`` writes one whole line and fsyncs it.
"""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path
from typing import Any, Iterator


def iter_jsonl_lines(path: str | os.PathLike) -> Iterator[tuple[int, str]]:
    """``(line_number, raw_line)`` of each non-blank line, one at a time (constant memory)."""
    with open(path, encoding="utf-8") as fh:
        for n, line in enumerate(fh, start=1):
            if line.strip():
                yield n, line


def parse_json_line(where: str, line: str) -> Any:
    """``json.loads(line)``; bad JSON raises ``ValueError`` starting with ``where``."""
    try:
        return json.loads(line)
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}: not valid JSON: {e.msg} (column {e.colno})") from None
    except RecursionError:
        raise ValueError(f"{where}: not valid JSON: nested too deeply") from None


def iter_jsonl(path: str | os.PathLike, *, skip_bad: bool = False) -> Iterator[tuple[str, Any]]:
    """``(where, value)`` per non-blank line, ``where`` = ``FILE:LINE``.

    A line that is not valid JSON raises ``ValueError`` naming ``FILE:LINE``, or is skipped
    with ``skip_bad`` (a torn line from an interrupted writer)."""
    for n, line in iter_jsonl_lines(path):
        where = f"{path}:{n}"
        try:
            yield where, parse_json_line(where, line)
        except ValueError:
            if not skip_bad:
                raise


def read_jsonl(path: str | os.PathLike) -> list[tuple[str, dict[str, Any]]]:
    """``[(where, record)]`` of a file that must exist; bad JSON raises naming ``FILE:LINE``."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such log file")
    return list(iter_jsonl(path))


def read_jsonl_values(path: str | os.PathLike, *, skip_bad: bool = False) -> list[Any]:
    """The values of a JSONL file, without their ``FILE:LINE``."""
    return [v for _, v in iter_jsonl(path, skip_bad=skip_bad)]


def iter_logged_ids(path: str | os.PathLike, key: str = "episode_id") -> Iterator[str]:
    """The ``key`` of each record already in a log (missing file: none; torn lines ignored)."""
    path = Path(path)
    if not path.exists():
        return
    for _, rec in iter_jsonl(path, skip_bad=True):
        if isinstance(rec, dict) and key in rec:
            yield str(rec[key])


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


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename (parents created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """``atomic_write_bytes`` of UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def write_json_any(path: str | os.PathLike, obj: Any) -> Path:
    """Write JSON, gzipped when the name ends in ``.gz`` (atomically: temporary file, rename)."""
    path = Path(path)
    data = json.dumps(obj, allow_nan=False, separators=(",", ":")).encode("utf-8")
    if path.name.endswith(".gz"):
        data = gzip.compress(data, compresslevel=6, mtime=0)
    return atomic_write_bytes(path, data)


__all__ = [
    "iter_jsonl_lines", "parse_json_line", "iter_jsonl", "read_jsonl", "read_jsonl_values", "iter_logged_ids",
    "append_jsonl", "read_json_any", "atomic_write_bytes", "atomic_write_text", "write_json_any",
]
