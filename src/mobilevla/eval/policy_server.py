"""A policy actor on Ray: one model copy that batches the decisions of many simulator tasks.

With ``ExecutorConfig(kind="ray", policy_actor=True)`` the runner starts one ``PolicyServer``
actor (``num_gpus`` and ``actor_cpus`` of its own, so a GPU node can serve the model while CPU
nodes step the simulators). Each simulator task plays its chunk in lockstep as usual
(``runner.play_batch``) through a ``RemotePolicy``, whose ``act_batch`` sends the chunk's
observations to the actor. The actor gathers the requests that arrive within ``window_s`` from
all tasks into one ``act_batch`` call of the real policy, whose per-episode state (prompt
history, frames, traces) it keeps, keyed by episode id. Decisions are batch-invariant (greedy
decoding), so the logs are those of a model copy per worker.
"""

from __future__ import annotations

import asyncio
from typing import Any, Sequence


class PolicyServer:
    """The actor's class (an asyncio actor: many tasks wait on it at once)."""

    def __init__(self, cfg_dict: dict[str, Any], window_s: float = 0.005):
        from .baselines import make_policy

        self.policy = make_policy(cfg_dict["policy"], seed=cfg_dict["seed"], **cfg_dict["policy_options"])
        self.window_s = float(window_s)
        self.pending: list[tuple[list[Any], list[dict[str, Any]], asyncio.Future]] = []
        self.flush: asyncio.Task | None = None
        self.calls = 0
        self.rows = 0

    async def reset(self, episodes: Sequence[Any]) -> None:
        for ep in episodes:
            self.policy.reset(ep)

    async def release(self, episode_ids: Sequence[str]) -> None:
        lanes = getattr(self.policy, "lanes", None)
        if isinstance(lanes, dict):
            for e in episode_ids:
                lanes.pop(str(e), None)

    async def act_batch(self, observations: Sequence[Any], infos: Sequence[dict[str, Any]]) -> list[Any]:
        fut = asyncio.get_running_loop().create_future()
        self.pending.append((list(observations), list(infos), fut))
        if self.flush is None:
            self.flush = asyncio.ensure_future(self._flush())
        return await fut

    async def _flush(self) -> None:
        await asyncio.sleep(self.window_s)
        batch, self.pending, self.flush = self.pending, [], None
        obs = [o for b in batch for o in b[0]]
        infos = [i for b in batch for i in b[1]]
        try:
            outs = list(self.policy.act_batch(obs, infos))
        except Exception as e:  # every waiting task gets the error
            for _, _, fut in batch:
                fut.set_exception(e)
            return
        self.calls += 1
        self.rows += len(obs)
        k = 0
        for o, _, fut in batch:
            fut.set_result(outs[k:k + len(o)])
            k += len(o)

    async def stats(self) -> dict[str, float]:
        return {"calls": self.calls, "rows": self.rows, "mean_batch": self.rows / max(1, self.calls)}


class RemotePolicy:
    """A simulator task's view of the actor: the runner's batched policy interface."""

    def __init__(self, server: Any):
        self.server = server
        self._reset: list[Any] = []

    def reset(self, episode: Any) -> None:
        self._reset.append(episode)  # sent with the first decision (one call for the chunk)

    def act_batch(self, observations: Sequence[Any], infos: Sequence[dict[str, Any]]) -> list[Any]:
        import ray

        if self._reset:
            ray.get(self.server.reset.remote(self._reset))
            self._reset = []
        return ray.get(self.server.act_batch.remote(list(observations), list(infos)))

    def release(self, episode_ids: Sequence[str]) -> None:
        import ray

        ray.get(self.server.release.remote(list(episode_ids)))


def start_policy_server(cfg_dict: dict[str, Any], ex: Any) -> Any:
    from ..executor import ray_init

    ray = ray_init(ex.address)
    actor = ray.remote(PolicyServer).options(num_cpus=ex.actor_cpus, num_gpus=ex.num_gpus, max_restarts=ex.max_retries,
                                             max_task_retries=ex.max_retries)
    server = actor.remote(cfg_dict)
    ray.get(server.stats.remote())  # wait until the model is loaded (and fail here if it cannot be)
    return server


def stop_policy_server(server: Any) -> dict[str, float]:
    import ray

    try:
        stats = ray.get(server.stats.remote())
    finally:
        ray.kill(server)
    return stats


__all__ = ["PolicyServer", "RemotePolicy", "start_policy_server", "stop_policy_server"]
