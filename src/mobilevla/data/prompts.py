"""Versioned prompt templates (``data/prompts/{granularity}_{version}.txt``) and their rendering.

A template file has comment lines (``#``), then a ``[system]`` and a ``[user]`` section; the
text is filled with ``str.format`` placeholders (literal braces doubled). Changing a file's
text changes its ``fingerprint`` and therefore every teacher-cache key built from it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from ..types import DEFAULT_BEHAVIORS

PROMPT_DIR = Path(__file__).with_name("prompts")


@dataclass(frozen=True)
class PromptTemplate:
    granularity: str
    version: str
    system: str
    user: str
    fingerprint: str  # sha256 of the file's text

    def render(self, request, behaviors=DEFAULT_BEHAVIORS, limits: str = "") -> tuple[str, str]:
        """``(system, user)`` text for one ``AnnotationRequest``."""
        values = {
            "instruction": request.instruction,
            "embodiment": {"go2": "Unitree Go2 quadruped", "g1": "Unitree G1 humanoid"}.get(request.embodiment, request.embodiment),
            "history_json": json.dumps(request.history, separators=(",", ":")),
            "facts_json": json.dumps(request.facts, indent=1, sort_keys=True),
            "frames": str(len(request.frames.get("rgb", []))),
            "behaviors": ", ".join(behaviors),
            "limits": limits,
            "plan": request.expert_answer,
        }
        try:
            return self.system.format(**values).strip(), self.user.format(**values).strip()
        except (KeyError, IndexError, ValueError) as e:
            raise ValueError(f"prompt template {self.granularity}_{self.version}.txt: bad placeholder: {e}") from None


@lru_cache(maxsize=None)
def load_template(granularity: str, version: str = "v1", directory: str | None = None) -> PromptTemplate:
    path = Path(directory or PROMPT_DIR) / f"{granularity}_{version}.txt"
    if not path.exists():
        have = sorted(p.stem for p in Path(directory or PROMPT_DIR).glob("*.txt"))
        raise FileNotFoundError(f"no prompt template {path} (available: {have})")
    text = path.read_text(encoding="utf-8")
    sections: dict[str, list[str]] = {}
    current = None
    for n, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if current is None and (not stripped or stripped.startswith("#")):
            continue
        if stripped in ("[system]", "[user]"):
            current = stripped[1:-1]
            if current in sections:
                raise ValueError(f"{path}:{n}: section [{current}] appears twice")
            sections[current] = []
            continue
        if current is None:
            raise ValueError(f"{path}:{n}: text before the [system] section")
        sections[current].append(line)
    for s in ("system", "user"):
        if s not in sections or not "\n".join(sections[s]).strip():
            raise ValueError(f"{path}: missing or empty [{s}] section")
    return PromptTemplate(
        granularity, version, "\n".join(sections["system"]), "\n".join(sections["user"]),
        hashlib.sha256(text.encode("utf-8")).hexdigest(),
    )
