"""Bounded work per request: size limits on the text fields of a request.

The server checks them in the frame handler, before a request is queued, so an oversized
``instruction`` or ``history`` is answered with ``bad_request`` at once and never reaches the
model thread that every connected robot shares. ``truncate_request`` is the backend's own
bound on what it tokenises (the last history entries, the head of the instruction).
numpy and msgpack only.
"""

from __future__ import annotations

from typing import Any

from . import protocol as P

MAX_INSTRUCTION_CHARS = 4096  # R2R/RxR instructions are well under 3000 characters
MAX_HISTORY_ENTRIES = 32  # the robot runtime sends 4 (runtime.history_steps)
MAX_HISTORY_ENTRY_BYTES = 4096  # one entry, packed: step, pose, action, nav_action, part


def check_text_fields(msg: dict[str, Any], max_instruction_chars: int, max_history_entries: int,
                      max_history_entry_bytes: int, instruction_key: str = "instruction") -> tuple[str, list | None]:
    """``(instruction, history)`` of a request, or ``ProtocolError(bad_request)`` naming the field."""
    instruction = msg.get(instruction_key)
    if not isinstance(instruction, str) or not instruction.strip():
        raise P.ProtocolError(P.ERR_BAD_REQUEST, f"'{instruction_key}' must be a non-empty string")
    if len(instruction) > max_instruction_chars:
        raise P.ProtocolError(
            P.ERR_BAD_REQUEST, f"'{instruction_key}' has {len(instruction)} characters, the limit is {max_instruction_chars}"
        )
    history = msg.get("history")
    if history is None:
        return instruction, None
    if not isinstance(history, list):
        raise P.ProtocolError(P.ERR_BAD_REQUEST, "'history' must be a list of maps")
    if len(history) > max_history_entries:
        raise P.ProtocolError(P.ERR_BAD_REQUEST, f"'history' has {len(history)} entries, the limit is {max_history_entries}")
    for i, entry in enumerate(history):
        if not isinstance(entry, dict):
            raise P.ProtocolError(P.ERR_BAD_REQUEST, f"history[{i}] must be a map, got {type(entry).__name__}")
        size = len(P.packb(entry))
        if size > max_history_entry_bytes:
            raise P.ProtocolError(P.ERR_BAD_REQUEST, f"history[{i}] packs to {size} bytes, the limit is {max_history_entry_bytes}")
    return instruction, history or None


def truncate_request(instruction: str, history: Any, max_instruction_chars: int = MAX_INSTRUCTION_CHARS,
                     max_history_entries: int = MAX_HISTORY_ENTRIES) -> tuple[str, Any]:
    """The head of the instruction and the most recent history entries, before tokenising."""
    if isinstance(instruction, str) and len(instruction) > max_instruction_chars:
        instruction = instruction[:max_instruction_chars]
    if isinstance(history, list) and len(history) > max_history_entries:
        history = history[-max_history_entries:]
    elif isinstance(history, str) and len(history) > max_history_entries * MAX_HISTORY_ENTRY_BYTES:
        history = history[-max_history_entries * MAX_HISTORY_ENTRY_BYTES:]
    return instruction, history


__all__ = ["MAX_INSTRUCTION_CHARS", "MAX_HISTORY_ENTRIES", "MAX_HISTORY_ENTRY_BYTES", "check_text_fields", "truncate_request"]
