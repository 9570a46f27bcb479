"""Latency from observation acquisition to command handoff, with the paper's breakdown.

Stages (ms), in the order a decision goes through them:

* ``preprocess``  robot: depth -> point cloud with the intrinsics, resizing, subsampling
* ``serialise``   robot packs the request + server unpacks and checks it
* ``network``     round trip minus everything the server reports (wire, TCP, websocket framing)
* ``inference``   server: batching wait + the VLA forward pass (reasoning included)
* ``decoding``    server's action decoder stage (when the model reports it) + robot unpacks the reply
* ``transmission`` robot: safety filter + the controller call that sends the command (SDK / DDS write)
* ``handoff``     robot: the rest until the controller has the command (watchdog feed, bookkeeping)

``total`` is measured directly (acquisition -> handoff), not summed, so the stages sum to it
up to clock granularity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

STAGES = ("preprocess", "serialise", "network", "inference", "decoding", "transmission", "handoff")


@dataclass
class LatencyRecord:
    stages: dict[str, float]
    total: float
    batch_size: int = 1

    @classmethod
    def from_parts(
        cls,
        preprocess: float,
        client: dict[str, float],
        server: dict[str, float],
        transmission: float,
        handoff: float,
        total: float,
    ) -> "LatencyRecord":
        server_total = server.get("server_total", 0.0)
        stages = {
            "preprocess": preprocess,
            "serialise": client.get("serialise", 0.0) + server.get("decode_request", 0.0),
            "network": max(client.get("rtt", 0.0) - server_total, 0.0),
            "inference": server.get("queue", 0.0) + server.get("inference", 0.0),
            "decoding": server.get("action_decoding", 0.0) + client.get("deserialise", 0.0),
            "transmission": transmission,
            "handoff": handoff,
        }
        return cls(stages, total, int(server.get("batch_size", 1)))


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    k = (len(s) - 1) * q / 100.0
    f, c = math.floor(k), math.ceil(k)
    return s[f] if f == c else s[f] + (s[c] - s[f]) * (k - f)


def mean_std(values: list[float]) -> tuple[float, float]:
    if not values:
        return float("nan"), float("nan")
    m = sum(values) / len(values)
    var = sum((v - m) ** 2 for v in values) / max(len(values) - 1, 1)
    return m, math.sqrt(var)


@dataclass
class LatencyStats:
    records: list[LatencyRecord] = field(default_factory=list)

    def add(self, r: LatencyRecord) -> None:
        self.records.append(r)

    def __len__(self) -> int:
        return len(self.records)

    def totals(self) -> list[float]:
        return [r.total for r in self.records]

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for name in STAGES + ("total",):
            vals = self.totals() if name == "total" else [r.stages[name] for r in self.records]
            m, s = mean_std(vals)
            out[name] = {"mean": m, "std": s, "p50": percentile(vals, 50), "p95": percentile(vals, 95), "p99": percentile(vals, 99)}
        return out

    def table(self, setting: str = "this run") -> str:
        """A markdown table shaped like the paper's deployment table (mean +- std, ms)."""
        s = self.summary()
        n = len(self.records)
        hz = 1e3 / s["total"]["mean"] if n and s["total"]["mean"] > 0 else float("nan")
        head = "| Setting | Decisions | Latency (ms) | p50 | p95 | p99 | Decision rate (Hz) |\n|---|---|---|---|---|---|---|\n"
        t = s["total"]
        row = f"| {setting} | {n} | {t['mean']:.1f} ± {t['std']:.1f} | {t['p50']:.1f} | {t['p95']:.1f} | {t['p99']:.1f} | {hz:.1f} |\n"
        br = "\n| Stage | mean ± std (ms) | p95 (ms) |\n|---|---|---|\n"
        for name in STAGES:
            v = s[name]
            br += f"| {name} | {v['mean']:.2f} ± {v['std']:.2f} | {v['p95']:.2f} |\n"
        return head + row + br


__all__ = ["STAGES", "LatencyRecord", "LatencyStats", "percentile", "mean_std"]
