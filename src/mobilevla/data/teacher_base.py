"""What every teacher shares: the reply, the one-method interface, the build error.

A teacher turns an ``AnnotationRequest`` into ``<think>..</think><answer>..</answer>`` with
``annotate(request) -> TeacherReply`` and never raises for a bad reply or a failed request: it
returns the text it got (possibly empty) and says what went wrong in ``meta["error"]`` /
``meta["finish_reason"]`` / ``meta["refusal"]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol


@dataclass
class TeacherReply:
    text: str
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.meta.get("error") and not self.meta.get("refusal") and self.meta.get("finish_reason", "stop") == "stop"


class Teacher(Protocol):
    name: str
    version: str
    concurrency: int

    def annotate(self, request) -> TeacherReply: ...


class TeacherError(RuntimeError):
    """A teacher that cannot be built (bad configuration, missing API key)."""


__all__ = ["TeacherReply", "Teacher", "TeacherError"]
