"""Where ``serve`` and ``robot run`` take the API key from, so it need not show in ``ps``.

In order: ``--api-key-file PATH`` (the first line of the file), ``--api-key KEY``, the
environment variable ``MOBILEVLA_API_KEY``, then ``MOBILEVLA_API_KEY_FILE`` (a path).
"""

from __future__ import annotations

import os
from pathlib import Path

ENV_KEY = "MOBILEVLA_API_KEY"
ENV_KEY_FILE = "MOBILEVLA_API_KEY_FILE"


def read_key_file(path: str | os.PathLike) -> str:
    """The key on the first line of ``path``; a clear error for a missing or empty file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ValueError(f"API key file {p}: cannot read it ({e.strerror or e})") from None
    key = text.splitlines()[0].strip() if text.strip() else ""
    if not key:
        raise ValueError(f"API key file {p}: the first line is empty")
    return key


def resolve_api_key(key: str | None = None, key_file: str | None = None, environ: dict | None = None) -> str | None:
    """The API key to use, or ``None`` for none (see the module docstring for the order)."""
    env = os.environ if environ is None else environ
    if key_file:
        return read_key_file(key_file)
    if key:
        return key
    if env.get(ENV_KEY):
        return env[ENV_KEY]
    if env.get(ENV_KEY_FILE):
        return read_key_file(env[ENV_KEY_FILE])
    return None


def is_loopback(host: str) -> bool:
    return host in ("localhost", "::1") or host.startswith("127.")


__all__ = ["ENV_KEY", "ENV_KEY_FILE", "is_loopback", "read_key_file", "resolve_api_key"]
