"""The policy interface of the evaluation runner, its registry, and the baseline policies.

A policy is anything with::

    reset(episode: EvalEpisode) -> None          # at the start of every episode
    act(observation, info: dict) -> TaskAction | PolicyOutput

``observation`` is what ``MobileVLAEnv`` returns (``mobilevla.types.Observation``), ``info``
the env's info dict (pose, position, geodesic_distance_m, ...). Returning a ``PolicyOutput``
lets the runner log the reasoning text. A policy may also define
``act_batch(observations, infos) -> list`` for batched inference: with ``RunConfig.batch_envs
> 1`` the runner plays that many episodes in lockstep (one env each, ``runner.play_batch``),
calling ``reset(episode)`` for each first and ``act_batch`` once per step over the episodes
still running, in a fixed order.

Register a new policy (e.g. a trained checkpoint) with ``register_policy(name, factory)``;
``factory(seed: int, **options) -> policy``, or ``register_policy(name, "module:attr")`` for a
factory imported on first use (how ``checkpoint``, ``eval.model_policy.CheckpointPolicy``, is
registered: this module imports nothing of the model).

Baselines (VLN-CE's units: forward 0.25 m and turns of 15 degrees per 0.25 s step):

* ``oracle``: ``mobilevla.tasks.oracle.TaskOracle``, a privileged scripted controller (shortest
  path + the task's skills) that knows the goal; it acts through ``env.step`` like any policy.
* ``random``: VLN-CE's random baseline: forward / left / right / stop drawn with the
  probabilities of R2R's reference actions (68 / 15 / 15 / 2 %); on QUARD and G1 it also
  draws a task behavior from the robot's skills 10 % of the time.
* ``forward``: forward-only: moves straight ahead for ``forward_steps`` steps (37, VLN-CE's
  mean reference length), then STOP.
"""

from __future__ import annotations

import math
import random
from typing import Any, Callable

from ..types import PolicyOutput, TaskAction

class _Registry(dict):
    """``{name: factory}``; a ``"module:attr"`` entry is imported when it is first looked up
    (in every process that does, spawned and Ray workers included)."""

    def __getitem__(self, name: str) -> Callable[..., Any]:
        f = super().__getitem__(name)
        if isinstance(f, str):
            import importlib

            mod, attr = f.split(":")
            f = getattr(importlib.import_module(mod), attr)
            super().__setitem__(name, f)
        return f

    def get(self, name: str, default: Any = None) -> Any:
        return self[name] if name in self else default


POLICIES: dict[str, Callable[..., Any]] = _Registry()

FORWARD_MPS = 1.0  # 0.25 m per 0.25 s control period
TURN_RADPS = math.radians(15.0) / 0.25


def register_policy(name: str, factory: "Callable[..., Any] | str") -> None:
    POLICIES[name] = factory


def make_policy(name: str, seed: int = 0, **options: Any) -> Any:
    if name not in POLICIES:
        import difflib

        close = difflib.get_close_matches(name, list(POLICIES), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown policy {name!r}{hint}; known: {sorted(POLICIES)}")
    return POLICIES[name](seed=seed, **options)


def as_action(out: Any) -> tuple[TaskAction, PolicyOutput | None]:
    if isinstance(out, PolicyOutput):
        return out.action, out
    if isinstance(out, TaskAction):
        return out, None
    raise TypeError(f"a policy must return TaskAction or PolicyOutput, got {type(out).__name__}")


class RandomPolicy:
    name = "random"
    needs_env = False

    def __init__(self, seed: int = 0, probs: tuple[float, float, float, float] = (0.02, 0.68, 0.15, 0.15), behavior_p: float = 0.1):
        self.base_seed = seed
        self.probs = probs
        self.behavior_p = behavior_p
        self.rng = random.Random(seed)
        self.skills: tuple[str, ...] = ()

    def reset(self, episode: Any) -> None:
        self.rng = random.Random(f"{self.base_seed}:{episode.episode_id}")
        self.skills = tuple(s for s in getattr(episode, "skills", ()) if s not in ("locomotion", "stop"))

    def act(self, observation: Any, info: dict[str, Any]) -> TaskAction:
        if self.skills and self.rng.random() < self.behavior_p:
            return TaskAction(0.0, 0.0, 0.0, self.rng.choice(self.skills))
        k = self.rng.choices(range(4), weights=self.probs)[0]
        return discrete_action(k)


class ForwardPolicy:
    name = "forward"
    needs_env = False

    def __init__(self, seed: int = 0, forward_steps: int = 37):
        self.forward_steps = forward_steps
        self.t = 0

    def reset(self, episode: Any) -> None:
        self.t = 0

    def act(self, observation: Any, info: dict[str, Any]) -> TaskAction:
        self.t += 1
        return discrete_action(1) if self.t <= self.forward_steps else TaskAction.stop()


def discrete_action(k: int) -> TaskAction:
    """VLN-CE id -> task-level command over one 0.25 s step: 0 STOP, 1 forward 0.25 m, 2/3 turn 15 deg."""
    if k == 0:
        return TaskAction.stop()
    if k == 1:
        return TaskAction(FORWARD_MPS, 0.0, 0.0, "locomotion")
    return TaskAction(0.0, 0.0, TURN_RADPS if k == 2 else -TURN_RADPS, "locomotion")


def _oracle(seed: int = 0, **options: Any) -> Any:
    from ..tasks.oracle import TaskOracle

    return TaskOracle(seed=seed, **options)


register_policy("oracle", _oracle)
register_policy("random", RandomPolicy)
register_policy("forward", ForwardPolicy)
register_policy("checkpoint", "mobilevla.eval.model_policy:CheckpointPolicy")
