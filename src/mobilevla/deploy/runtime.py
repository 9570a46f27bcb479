"""The robot-side loop: sense -> preprocess -> serialise -> send -> receive -> safety -> controller.

    controller = make_controller("go2", network_interface="eth0")
    client = PolicyClient("ws://gpu-box:8765", api_key=KEY)
    result = RobotRuntime(controller, client, "walk to the door", RuntimeConfig()).run()
    print(result.latency.table("Go2"))

Safety holds whatever the network does: every command goes through ``SafetyFilter``; the
``Watchdog`` thread calls ``controller.stop()`` when no fresh command reached the controller
within ``watchdog_s``; an error reply or a lost connection stops the robot at once, and the
runtime reconnects with exponential backoff. Every request names the robot that acts
(``robot``: go2 or g1; for the simulator, the simulated one), so the policy answers with
that robot's behaviors only. A policy's stop can be made to await its confirmation
(``RuntimeConfig.stop_confirmations``, by default what the server's metadata advertises: the
checkpoint's ``model.stop_confirmations``): the robot takes one forward step instead, and obeys
the stop when the next reply says stop again, as the evaluation plays it
(``history.StopConfirmation``). Likewise a turn on the spot can be made to keep its direction
(``RuntimeConfig.turn_commitment``, by default the checkpoint's ``model.turn_commitment``;
``history.TurnCommitment``). numpy, msgpack and websockets only.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from ..history import StopConfirmation, TurnCommitment, check_stop_confirmations, check_turn_commitment, history_entry, known_pose, nav_text, pose_list, prompt_history, reasoning_part
from ..types import TaskAction
from .client import AuthError, ConnectionLost, InferReply, PolicyClient, ServerError
from .config import RuntimeConfig
from .latency import LatencyRecord, LatencyStats
from .preprocess import Preprocessor
from .robots.base import Controller
from .safety import SAFETY_STOPS, Backoff, SafetyFilter, Watchdog, check_reaches_zero, intersect_limits, limits_from_dict

log = logging.getLogger("mobilevla.deploy.runtime")


@dataclass
class StepRecord:
    step: int
    action: TaskAction  # what the controller received
    raw: TaskAction  # what the server sent
    reasoning: str
    safety: list[str]
    latency: LatencyRecord


@dataclass
class RunResult:
    steps: int = 0
    latency: LatencyStats = field(default_factory=LatencyStats)
    records: list[StepRecord] = field(default_factory=list)
    reconnects: int = 0
    connection_failures: int = 0
    server_errors: list[str] = field(default_factory=list)
    watchdog_trips: int = 0
    safety_counts: dict[str, int] = field(default_factory=dict)
    ended_by: str = ""
    gave_up: bool = False  # the server stayed unreachable for give_up_after_s
    metadata: dict | None = None


class RobotRuntime:
    def __init__(
        self,
        controller: Controller,
        client: PolicyClient,
        instruction: str,
        config: RuntimeConfig | None = None,
        on_step: Callable[[StepRecord], None] | None = None,
        keep_records: int = 10_000,
        robot: str | None = None,
    ):
        self.controller = controller
        # the embodiment each request names (one of the server's metadata robots); None: the
        # controller's own (SimController.robot, else the controller's name: go2 / g1)
        self.robot = robot
        self.request_robot: str | None = None  # what the requests carry (set at connect time)
        self.client = client
        self.instruction = instruction
        self.config = config or RuntimeConfig()
        self.on_step = on_step
        self.keep_records = keep_records
        self._stop = threading.Event()
        self.watchdog: Watchdog | None = None
        self.safety: SafetyFilter | None = None
        self.preprocessor: Preprocessor | None = None
        self.stop_rule: StopConfirmation | None = None  # set from the config or the metadata at connect time
        self.turn_rule: TurnCommitment | None = None  # likewise

    def request_stop(self) -> None:
        """Ask the loop to end after the current step (thread-safe)."""
        self._stop.set()

    # ------------------------------------------------------------------ set-up
    def _configure(self, meta: dict) -> None:
        """Safety from the metadata: limits that exclude 0 are refused (``UnsafeLimits``); the
        behaviors are the embodiment's and the server's in common (none in common: stop only)."""
        server_limits = limits_from_dict(meta.get("action_limits"))
        if server_limits is not None:
            check_reaches_zero(server_limits, f"{getattr(self.client, 'url', 'server')}: the server's action_limits")
        limits = intersect_limits(self.controller.limits, server_limits)
        behaviors = frozenset(self.controller.behaviors) or None  # None: the controller takes any
        if meta.get("behaviors"):
            server = frozenset(str(b) for b in meta["behaviors"])
            behaviors = behaviors & server if behaviors is not None else server
        self.safety = SafetyFilter(limits, behaviors, self.safety.counts if self.safety else {})
        self.request_robot = self._request_robot(meta)
        n = self.config.stop_confirmations
        if n is None:
            n = check_stop_confirmations(meta.get("stop_confirmations", 0),
                                         f"{getattr(self.client, 'url', 'server')}: the server's stop_confirmations")
        rate = self.config.control_rate_hz
        period = 1.0 / rate if rate > 0 else 0.25
        if self.stop_rule is None or self.stop_rule.confirmations != n:  # a reconnect keeps the pending stop
            self.stop_rule = StopConfirmation(n, control_period_s=period)
        commit = self.config.turn_commitment
        if commit is None:
            commit = check_turn_commitment(meta.get("turn_commitment", False),
                                           f"{getattr(self.client, 'url', 'server')}: the server's turn_commitment")
        if self.turn_rule is None or self.turn_rule.enabled != commit:  # a reconnect keeps the turn under way
            self.turn_rule = TurnCommitment(commit, control_period_s=period)
        if self.preprocessor is None:
            self.preprocessor = Preprocessor(
                meta.get("observation_spec", {}), self.controller.robot_T_camera, self.config.seed, self.config.num_points
            )

    def _request_robot(self, meta: dict) -> str | None:
        """The robot each request names: the one asked for (``ValueError`` when the server does
        not serve it), else the controller's when the server serves it, else none (unrestricted)."""
        served = meta.get("robots")
        if self.robot is not None:
            if served is not None and self.robot not in served:
                raise ValueError(f"{getattr(self.client, 'url', 'server')}: the server serves the robots {list(served)}, "
                                 f"not {self.robot!r}")
            return self.robot
        own = getattr(self.controller, "robot", None)
        own = own if isinstance(own, str) else self.controller.name
        return own if own in (served or ()) else None

    def _connect(self, result: RunResult, deadline: float) -> bool:
        """Connect with backoff until it works, the run is stopped, or the give-up time passes."""
        backoff = Backoff(self.config.reconnect_initial_s, self.config.reconnect_max_s)
        first = result.metadata is None
        lost_since = time.monotonic()
        while not self._stop.is_set():
            try:
                meta = self.client.connect()
            except AuthError:
                raise
            except ConnectionLost as e:
                result.connection_failures += 1
                give_up = self.config.give_up_after_s
                if give_up and time.monotonic() - lost_since > give_up:
                    result.ended_by = f"server unreachable for {give_up:.1f} s: {e}"
                    result.gave_up = True
                    return False
                delay = backoff.next()
                if time.monotonic() + delay > deadline:
                    result.ended_by = f"time limit while reconnecting: {e}"
                    return False
                log.warning("%s; retrying in %.2f s", e, delay)
                self._stop.wait(delay)
                continue
            if not first:
                result.reconnects += 1
            result.metadata = meta
            self._configure(meta)
            return True
        result.ended_by = result.ended_by or "stopped"
        return False

    # ------------------------------------------------------------------ loop
    # Each request carries the last ``history_steps`` state-action pairs in the training data's
    # form: step index, pose, action and the command as the motion it produced (from the
    # odometry poses before and after it; without odometry, the command the action amounts to),
    # by the rule the evaluation's checkpoint policy uses (history.prompt_history).
    def run(self) -> RunResult:
        cfg = self.config
        result = RunResult()
        t_start = time.monotonic()
        deadline = t_start + cfg.max_duration_s if cfg.max_duration_s > 0 else float("inf")
        period = 1.0 / cfg.control_rate_hz if cfg.control_rate_hz > 0 else 0.0
        history: list[dict] = []  # mobilevla.history.history_entry dicts, as in the training data
        last_pose = None
        self.stop_rule = None  # a new run: no stop pending (set at connect time, kept across reconnects)
        self.turn_rule = None  # and no turn under way
        if self.preprocessor is not None:  # nor the frames of an earlier run
            self.preprocessor.reset()
        self.controller.connect()
        self.watchdog = Watchdog(cfg.watchdog_s, self.controller.stop).start()
        try:
            if not self._connect(result, deadline):
                return result
            while not self._stop.is_set():
                if cfg.max_steps and result.steps >= cfg.max_steps:
                    result.ended_by = "max_steps"
                    break
                if time.monotonic() >= deadline:
                    result.ended_by = "max_duration"
                    break
                if self.controller.done:
                    result.ended_by = "episode_done"
                    break
                t_period = time.monotonic()
                obs = self.controller.get_observation()
                t_acq = time.perf_counter()  # observation acquired: the latency clock starts
                wire = self.preprocessor(obs)
                t_pre = time.perf_counter()
                try:
                    pose = known_pose(obs)
                    sent = prompt_history(history, last_pose, pose, cfg.history_steps)  # the last command as the motion it produced
                    last_pose = pose
                    reply: InferReply = self.client.infer(wire, self.instruction, sent, robot=self.request_robot)
                except ServerError as e:
                    self.controller.stop()
                    result.server_errors.append(str(e))
                    log.error("server error: %s (robot stopped)", e)
                    self._stop.wait(max(period, 0.05))
                    continue
                except ConnectionLost as e:
                    self.controller.stop()
                    log.warning("lost the server (%s): robot stopped, reconnecting", e)
                    if not self._connect(result, deadline):
                        break
                    continue
                t_rx = time.perf_counter()
                decided = self.stop_rule(reply.action)  # a stop that awaits its confirmation: one forward step
                decided = self.turn_rule(decided)  # a turn on the spot keeps the direction under way
                action, events = self.safety(decided)
                if any(e.kind in SAFETY_STOPS for e in events):
                    self.controller.safety_stop()  # not the policy's stop: an episode goes on
                else:
                    self.controller.send_command(action)
                t_tx = time.perf_counter()
                self.watchdog.feed()
                history.append(history_entry(result.steps, pose_list(obs), action, nav_text(action, period or 0.25),
                                             reasoning_part(reply.reasoning)))
                del history[:-16]
                t_hand = time.perf_counter()
                rec = LatencyRecord.from_parts(
                    (t_pre - t_acq) * 1e3, reply.client_timing_ms, reply.server_timing_ms,
                    (t_tx - t_rx) * 1e3, (t_hand - t_tx) * 1e3, (t_hand - t_acq) * 1e3,
                )
                result.latency.add(rec)
                step = StepRecord(result.steps, action, reply.action, reply.reasoning, [e.kind for e in events], rec)
                if len(result.records) < self.keep_records:
                    result.records.append(step)
                result.steps += 1
                if self.on_step is not None:
                    self.on_step(step)
                if cfg.stop_on_stop_behavior and action.behavior == "stop" and reply.action.behavior == "stop":
                    result.ended_by = "policy_stop"
                    break
                if period:
                    self._stop.wait(max(period - (time.monotonic() - t_period), 0.0))
            else:
                result.ended_by = result.ended_by or "stopped"
        finally:
            self.controller.stop()
            self.watchdog.close()
            result.watchdog_trips = self.watchdog.trips
            if self.safety is not None:
                result.safety_counts = dict(self.safety.counts)
            self.client.close()
            self.controller.disconnect()
        return result

