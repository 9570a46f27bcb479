"""Per-episode JSONL logs (design.md section 4) and ground-truth files: read, write, append.

One log line per episode::

    {"episode_id": str, "positions": [[x, y, z], ...], "geodesic_distances": [d0, ...],
     "stopped": bool, ...extra fields}

``positions`` use the R2R-CE convention (y up; ``mobilevla.tasks.vln.sim_to_r2r``), one
entry per step with the reset position first. The runner adds ``suite``, ``split``,
``task``, ``success``, ``actions`` (``TaskAction.to_dict()`` per step), ``step_ms``,
``reasoning`` (optional text per step) and suite-specific fields (QUARD ``task``; G1
``scenario``, ``nav_success``, ``manip_success``, ``failure``).

The readers and writers themselves are the package's generic ones (``mobilevla.io``).
"""

from __future__ import annotations

from ..io import append_jsonl, iter_logged_ids, read_json_any, read_jsonl, write_json_any

__all__ = ["append_jsonl", "iter_logged_ids", "read_json_any", "read_jsonl", "write_json_any"]
