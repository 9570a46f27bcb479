"""Output paths built from other people's data: ids become safe folder names, and every
path is checked to lie under the output folder before anything is written there.

``safe_name("/../../../x")`` is ``x-<hash>`` (and ``quard-/../x`` is ``quard-_x-<hash>``): only letters, digits, ``.``, ``_`` and ``-`` are
kept, never a leading dot (so never ``..``), and a name that had to change carries a short
hash of the original so that two different ids never share a folder.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path, PurePosixPath

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")
_DOTS = re.compile(r"[._]*_[._]*")  # "_.._" -> "_": no runs of dots left from a climbing path
MAX_NAME = 100


def safe_name(text: str) -> str:
    """One path component made from ``text`` (an episode id, a file name)."""
    name = _DOTS.sub("_", _UNSAFE.sub("_", str(text))).lstrip("._-")[:MAX_NAME].rstrip(".") or "_"
    if name != text:
        name = f"{name}-{hashlib.blake2b(str(text).encode('utf-8'), digest_size=4).hexdigest()}"
    return name


def safe_relpath(rel: str) -> str:
    """A relative path made of safe names; ``..``, ``.`` and empty parts (and a leading
    ``/``) are dropped, so the result never climbs out of the folder it is joined to."""
    parts = [p for p in PurePosixPath(str(rel).replace("\\", "/")).parts if p not in ("", ".", "..", "/")]
    return "/".join(safe_name(p) for p in parts) or "_"


def under(out_dir: str | os.PathLike, path: str | os.PathLike) -> Path:
    """``path`` when it lies under ``out_dir`` (links resolved), else ``ValueError``."""
    root = Path(out_dir).resolve()
    p = Path(path).resolve()
    if p != root and root not in p.parents:
        raise ValueError(f"refusing to write {path}: it is not under the output folder {out_dir}")
    return Path(path)


__all__ = ["safe_name", "safe_relpath", "under"]
