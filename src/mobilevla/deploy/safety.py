"""Robot-side safety: velocity clamps per embodiment, non-finite -> stop, and a watchdog.

Everything a command goes through between the network and the controller lives here, so
that the same rules hold for the simulator, the Go2 and the G1.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from ..types import TaskAction, VelocityLimits

log = logging.getLogger("mobilevla.deploy.safety")


class UnsafeLimits(ValueError):
    """Velocity limits under which the robot could not stop (a range that excludes 0)."""


def check_reaches_zero(limits: VelocityLimits, source: str) -> VelocityLimits:
    """``limits`` when every range holds 0 (a stop must stay a stop), else ``UnsafeLimits``."""
    for name in ("vx", "vy", "omega"):
        lo, hi = getattr(limits, name)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= 0.0 <= hi):
            raise UnsafeLimits(
                f"{source}: {name} range [{lo}, {hi}] excludes 0, so the robot could not stop; refusing to drive with it"
            )
    return limits


def intersect_limits(a: VelocityLimits, b: VelocityLimits | None) -> VelocityLimits:
    """The tighter of two limit sets (per bound); ``b=None`` returns ``a``."""
    if b is None:
        return a

    def i(x: tuple[float, float], y: tuple[float, float]) -> tuple[float, float]:
        lo, hi = max(x[0], y[0]), min(x[1], y[1])
        if lo > hi:  # disjoint ranges: only standing still is safe
            return (0.0, 0.0)
        return (lo, hi)

    return VelocityLimits(i(a.vx, b.vx), i(a.vy, b.vy), i(a.omega, b.omega))


def limits_from_dict(d: dict | None) -> VelocityLimits | None:
    """Advertised limits ``{"vx": [lo, hi], ...}``; ``UnsafeLimits`` for a malformed map."""
    if not d:
        return None
    try:
        pairs = {k: (float(d[k][0]), float(d[k][1])) for k in ("vx", "vy", "omega") if len(d[k]) == 2}
        return VelocityLimits(pairs["vx"], pairs["vy"], pairs["omega"])
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise UnsafeLimits(f"malformed action_limits {d!r}: {type(e).__name__}: {e}") from None


@dataclass
class SafetyEvent:
    kind: str  # non_finite | clamped | unknown_behavior | unsupported_behavior
    detail: str


@dataclass
class SafetyFilter:
    """Turn whatever came over the network into a command the embodiment may execute.

    * any non-finite component (NaN, +-inf) -> ``TaskAction.stop()``;
    * a behavior outside ``behaviors`` -> stop (``None``: any behavior; an empty set, e.g. when
      the server and the embodiment share no behavior, allows ``stop`` only);
    * ``stop`` is always (0, 0, 0), whatever velocity came with it;
    * each velocity clamped into ``limits`` (the embodiment's safe defaults intersected with
      the server's advertised action limits); every range must hold 0 (``UnsafeLimits``).
    """

    limits: VelocityLimits
    behaviors: frozenset[str] | None = None  # None: any; empty: stop only
    counts: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_reaches_zero(self.limits, "safety limits")

    def __call__(self, action: TaskAction) -> tuple[TaskAction, list[SafetyEvent]]:
        events: list[SafetyEvent] = []
        if not action.is_finite():
            events.append(SafetyEvent("non_finite", f"non-finite command {action.velocity} -> stop"))
            return self._count(TaskAction.stop(), events)
        if action.behavior == "stop":
            return self._count(TaskAction.stop(), events)
        if self.behaviors is not None and action.behavior not in self.behaviors:
            events.append(SafetyEvent("unsupported_behavior", f"behavior {action.behavior!r} not supported here -> stop"))
            return self._count(TaskAction.stop(), events)
        clamped = self.limits.clamp(action)
        if clamped.velocity != action.velocity:
            events.append(SafetyEvent("clamped", f"{action.velocity} -> {clamped.velocity}"))
        return self._count(clamped, events)

    def _count(self, action: TaskAction, events: list[SafetyEvent]) -> tuple[TaskAction, list[SafetyEvent]]:
        for e in events:
            self.counts[e.kind] = self.counts.get(e.kind, 0) + 1
            log.debug("safety: %s", e.detail)
        return action, events


class Watchdog:
    """Calls ``on_timeout`` (once per lapse) when ``feed`` was not called within ``deadline_s``.

    Runs in its own thread so that a runtime blocked on the network cannot keep the robot
    moving. ``trips`` counts the lapses; ``last_trip_delay_s`` is how late the last stop came
    after the deadline started (for the fault tests).
    """

    def __init__(self, deadline_s: float, on_timeout: Callable[[], None], poll_s: float | None = None):
        if deadline_s <= 0:
            raise ValueError("watchdog deadline must be > 0")
        self.deadline_s = deadline_s
        self.on_timeout = on_timeout
        self.poll_s = poll_s or min(0.02, deadline_s / 10)
        self._last = time.monotonic()
        self._armed = False
        self._tripped = False
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.trips = 0
        self.trip_times: list[float] = []
        self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)

    def start(self) -> "Watchdog":
        self._thread.start()
        return self

    def feed(self) -> None:
        """A fresh command was handed to the controller."""
        with self._lock:
            self._last = time.monotonic()
            self._armed = True
            self._tripped = False

    def disarm(self) -> None:
        with self._lock:
            self._armed = False

    @property
    def last_feed(self) -> float:
        return self._last

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            with self._lock:
                due = self._armed and not self._tripped and time.monotonic() - self._last > self.deadline_s
                if due:
                    self._tripped = True
            if due:
                self.trips += 1
                self.trip_times.append(time.monotonic())
                log.warning("watchdog: no fresh command for %.2f s -> stop", self.deadline_s)
                try:
                    self.on_timeout()
                except Exception as e:  # the watchdog must survive a failing stop
                    log.error("watchdog stop failed: %s", e)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)


class Backoff:
    """Exponential reconnection backoff: initial, 2x each failure, capped; reset on success."""

    def __init__(self, initial_s: float, max_s: float):
        self.initial_s = initial_s
        self.max_s = max_s
        self._next = initial_s

    def next(self) -> float:
        d = self._next
        self._next = min(self._next * 2.0, self.max_s)
        return d

    def reset(self) -> None:
        self._next = self.initial_s


# Safety events that turned a command into a stop: the robot halts, the policy did not decide to.
SAFETY_STOPS = frozenset({"non_finite", "unsupported_behavior"})

__all__ = ["SafetyFilter", "SafetyEvent", "Watchdog", "Backoff", "UnsafeLimits", "SAFETY_STOPS", "check_reaches_zero",
           "intersect_limits", "limits_from_dict"]
