"""Deployment configuration (owned by ``mobilevla.deploy``)."""

from __future__ import annotations

from dataclasses import dataclass

from .limits import MAX_HISTORY_ENTRIES, MAX_HISTORY_ENTRY_BYTES, MAX_INSTRUCTION_CHARS


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"  # loopback by default: expose on a LAN only on purpose (--host 0.0.0.0)
    port: int = 8765  # 0: pick a free port (tests)
    max_batch: int = 8  # requests from several robots answered by one act_batch call
    batch_window_ms: float = 5.0  # how long a partial batch waits for more robots
    max_frame_bytes: int = 16 * 1024 * 1024  # a larger frame closes that connection with 1009
    control_rate_hz: float = 4.0  # advertised in the metadata (the paper's ~4 Hz decisions)
    open_timeout_s: float = 10.0  # a client that does not finish the handshake in time is dropped
    ping_interval_s: float = 20.0  # websocket keepalive pings; 0: off
    ping_timeout_s: float = 20.0
    # bounded work per request (deploy.limits): checked before a request is queued
    max_instruction_chars: int = MAX_INSTRUCTION_CHARS
    max_history_entries: int = MAX_HISTORY_ENTRIES
    max_history_entry_bytes: int = MAX_HISTORY_ENTRY_BYTES
    openpi: bool = True  # a frame without our envelope is an openpi request (deploy.openpi)

    def __post_init__(self) -> None:
        if min(self.max_instruction_chars, self.max_history_entries, self.max_history_entry_bytes) < 1:
            raise ValueError("max_instruction_chars, max_history_entries and max_history_entry_bytes must be >= 1")
        if self.max_batch < 1:
            raise ValueError("max_batch must be >= 1")
        if self.batch_window_ms < 0:
            raise ValueError("batch_window_ms must be >= 0")
        if self.max_frame_bytes < 1024:
            raise ValueError("max_frame_bytes must be >= 1024")


@dataclass
class RuntimeConfig:
    watchdog_s: float = 0.75  # stop the robot when no fresh command arrives within this deadline
    control_rate_hz: float = 4.0  # decisions per second the runtime asks for (0: as fast as possible)
    reconnect_initial_s: float = 0.2  # first backoff after a lost connection, doubled each failure
    reconnect_max_s: float = 5.0
    request_timeout_s: float = 5.0  # a reply slower than this counts as a lost connection
    open_timeout_s: float = 5.0
    give_up_after_s: float = 0.0  # end the run when the server stays unreachable this long (0: keep trying)
    max_steps: int = 0  # 0: until the controller reports done (or Ctrl-C)
    max_duration_s: float = 0.0  # 0: no limit
    stop_on_stop_behavior: bool = False  # end the episode when the policy says "stop"
    # a stop obeyed only when the policy says stop again after this many forward steps
    # (mobilevla.history.StopConfirmation, as the evaluation plays it); None: the server's
    # metadata's stop_confirmations (the checkpoint's), 0 when it has none
    stop_confirmations: int | None = None
    # a turn on the spot keeps its direction (mobilevla.history.TurnCommitment, as the evaluation
    # plays it); None: the server's metadata's turn_commitment (the checkpoint's), off when it has none
    turn_commitment: bool | None = None
    num_points: int = 0  # 0: what the server's metadata asks for
    # state-action pairs sent with each request, written like the training data's histories
    # (mobilevla.history.history_entry; the data engine's default data.history_steps is 4)
    history_steps: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        if self.watchdog_s <= 0:
            raise ValueError("watchdog_s must be > 0")
        if self.history_steps < 0:
            raise ValueError(f"history_steps must be >= 0, got {self.history_steps}")
        if self.stop_confirmations is not None:
            from ..history import check_stop_confirmations

            check_stop_confirmations(self.stop_confirmations, "RuntimeConfig.stop_confirmations")
        if self.turn_commitment is not None:
            from ..history import check_turn_commitment

            check_turn_commitment(self.turn_commitment, "RuntimeConfig.turn_commitment")
        if self.reconnect_initial_s <= 0 or self.reconnect_max_s < self.reconnect_initial_s:
            raise ValueError("need 0 < reconnect_initial_s <= reconnect_max_s")
