"""Deployment configuration (owned by ``mobilevla.deploy``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8765
    max_batch: int = 8
    batch_window_ms: float = 5.0
    max_frame_bytes: int = 16 * 1024 * 1024


@dataclass
class RuntimeConfig:
    watchdog_s: float = 0.75  # stop the robot when no fresh command arrives within this deadline
    control_rate_hz: float = 4.0
    reconnect_initial_s: float = 0.2
    reconnect_max_s: float = 5.0
