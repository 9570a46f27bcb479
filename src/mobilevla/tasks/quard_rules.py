"""The QUARD tasks' success rules and time limits, under the tasks' name.

The rules live in ``mobilevla.sim.quard_rules`` (pure functions over robot states), because the
simulator's expert stops by them too and the simulator sits below the tasks; the suites score
QUARD episodes with the same functions.
"""

from __future__ import annotations

from ..sim.quard_rules import (
    CRAWL_OFFSET,
    DISTINGUISH_BEARING_DEG,
    DISTINGUISH_LATERAL_M,
    GO_THROUGH_OFFSET,
    QUARD_DIFFICULTY,
    QUARD_TASKS,
    QUARD_TIME_LIMIT_S,
    REACH_M,
    UNLOAD_M,
    QuardGoal,
    QuardState,
    facing,
    quard_success,
    time_limit_steps,
)

__all__ = [
    "CRAWL_OFFSET", "DISTINGUISH_BEARING_DEG", "DISTINGUISH_LATERAL_M", "GO_THROUGH_OFFSET", "QUARD_DIFFICULTY",
    "QUARD_TASKS", "QUARD_TIME_LIMIT_S", "REACH_M", "UNLOAD_M", "QuardGoal", "QuardState", "facing", "quard_success",
    "time_limit_steps",
]
