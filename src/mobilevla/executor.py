"""Where chunks of episodes run: a local spawn pool (the default) or a Ray cluster.

The evaluation runner (``eval.runner``), the data engine's expert rollouts
(``data.simsource.record_preset``) and the DAgger policy rollouts (``eval.rollouts``) cut
their work into chunks of episodes and hand each chunk to ``Executor.map_unordered(fn,
chunks)``, one task per chunk; ``fn`` is a module-level function (the workers import it by
name) and returns plain data (log records, folder names). Only the caller writes the run's
files, as each task's result arrives, so a task that dies is simply run again (Ray retries it
on another worker) and nothing is written twice.

* ``local``: ``workers == 1`` runs the chunks in this process; more workers are a
  ``concurrent.futures`` pool of ``spawn``ed processes (MuJoCo renderers must not be forked).
* ``ray``: each chunk is a Ray task with ``num_cpus`` / ``num_gpus`` of its own
  (``address``: ``None`` starts a local cluster, ``"auto"`` or ``HOST:PORT`` joins a running
  one). ``workers > 1`` caps the tasks in flight; otherwise the cluster's resources do.
  ``policy_actor``: the model runs in one actor (``num_gpus`` there) that batches the decisions
  of all simulator tasks, instead of a model copy in every worker (see docs/distributed.md).

Ray is an optional dependency (``pip install mobilevla[distributed]``), imported only by the
``ray`` backend.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Any, Callable, Iterator, Sequence

KINDS = ("local", "ray")
_WORKER_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass
class ExecutorConfig:
    kind: str = "local"  # local | ray
    address: str | None = None  # ray: None starts a local cluster; "auto" or HOST:PORT joins one
    num_cpus: float = 1.0  # ray: CPUs per simulator task
    num_gpus: float = 0.0  # ray: GPUs per simulator task, or of the policy actor with policy_actor
    policy_actor: bool = False  # ray: one model copy in an actor serving batched decisions to all tasks
    actor_cpus: float = 1.0  # ray: CPUs reserved for the policy actor
    max_retries: int = 3  # ray: reruns of a task whose worker died

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"executor must be one of {list(KINDS)}, got {self.kind!r}")
        if self.policy_actor and self.kind != "ray":
            raise ValueError("policy_actor needs the ray executor")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def as_executor(x: "ExecutorConfig | str | dict | None") -> "ExecutorConfig":
    if x is None:
        return ExecutorConfig()
    if isinstance(x, ExecutorConfig):
        return x
    if isinstance(x, str):
        return ExecutorConfig(kind=x)
    return ExecutorConfig(**x)


def map_unordered(fn: Callable[..., Any], items: Sequence[Any], *, workers: int = 1,
                  executor: "ExecutorConfig | str | None" = None, extra: Sequence[Any] = ()) -> Iterator[Any]:
    """``fn(item, *extra)`` for every item, yielded as each finishes (any order)."""
    ex = as_executor(executor)
    if not items:
        return iter(())
    if ex.kind == "ray":
        return _ray_map(fn, items, workers, ex, tuple(extra))
    return _local_map(fn, items, workers, tuple(extra))


def _local_map(fn: Callable[..., Any], items: Sequence[Any], workers: int, extra: tuple) -> Iterator[Any]:
    if workers <= 1:
        for it in items:
            yield fn(it, *extra)
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    with ProcessPoolExecutor(max_workers=min(workers, len(items)), mp_context=mp.get_context("spawn")) as pool:
        pending = {pool.submit(fn, it, *extra) for it in items}
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    yield f.result()
        finally:
            for f in pending:
                f.cancel()


# --------------------------------------------------------------------------------------
# Ray
# --------------------------------------------------------------------------------------


def ray_init(address: str | None = None, **kw: Any):
    """``ray.init`` once per process (a no-op when Ray is already initialised)."""
    try:
        import ray
    except ImportError:
        raise RuntimeError("the ray executor needs Ray: pip install 'mobilevla[distributed]'") from None
    if not ray.is_initialized():
        _hide_broken_pyarrow()
        env = {k: os.environ[k] for k in _WORKER_ENV if k in os.environ}
        env.setdefault("MUJOCO_GL", "egl")
        runtime_env = {"env_vars": env, "worker_process_setup_hook": "mobilevla.executor._hide_broken_pyarrow"}
        if address is None:  # a cluster of this machine only: its servers listen on the loopback
            kw.setdefault("_node_ip_address", "127.0.0.1")
        ray.init(address=address, runtime_env=runtime_env, log_to_driver=False, **kw)
    return ray


def _hide_broken_pyarrow() -> None:
    """Ray registers Arrow serializers when ``pyarrow`` imports, and only skips them when it is
    not installed at all: a ``pyarrow`` built for another NumPy (``ImportError`` on import)
    would fail every task. Such a ``pyarrow`` is hidden from this process (Arrow is not used)."""
    import sys

    if "pyarrow" in sys.modules:
        return
    try:
        import pyarrow  # noqa: F401
    except ModuleNotFoundError:
        pass
    except ImportError:
        sys.modules["pyarrow"] = None  # type: ignore[assignment]  # import pyarrow -> ModuleNotFoundError


def _ray_map(fn: Callable[..., Any], items: Sequence[Any], workers: int, ex: ExecutorConfig, extra: tuple) -> Iterator[Any]:
    ray = ray_init(ex.address)
    task = ray.remote(fn).options(num_cpus=ex.num_cpus, num_gpus=0 if ex.policy_actor else ex.num_gpus,
                                  max_retries=ex.max_retries, retry_exceptions=False)
    cap = workers if workers > 1 else len(items)
    queue = list(items)[::-1]
    pending: list[Any] = []
    try:
        while queue or pending:
            while queue and len(pending) < cap:
                pending.append(task.remote(queue.pop(), *extra))
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)


def iter_chunks(items: Sequence[Any], size: int) -> list[list[Any]]:
    size = max(1, int(size))
    return [list(items[k:k + size]) for k in range(0, len(items), size)]


def add_cli_arguments(p: Any) -> None:
    """``--executor local|ray``, ``--address``, ``--num-cpus``, ``--num-gpus``, ``--policy-actor``."""
    p.add_argument("--executor", choices=KINDS, default="local",
                   help="local: spawned worker processes on this machine; ray: tasks on a Ray cluster")
    p.add_argument("--address", default=None, help="with --executor ray: 'auto' or HOST:PORT of a running cluster "
                   "(default: start a local one)")
    p.add_argument("--num-cpus", type=float, default=1.0, help="with --executor ray: CPUs per simulator task")
    p.add_argument("--num-gpus", type=float, default=0.0, help="with --executor ray: GPUs per task (or of the policy actor)")
    p.add_argument("--policy-actor", action="store_true", help="with --executor ray: one model copy in an actor that "
                   "batches the decisions of all simulator tasks")
    p.add_argument("--actor-cpus", type=float, default=1.0, help="with --policy-actor: CPUs reserved for the policy actor")


def from_cli(args: Any) -> ExecutorConfig:
    return ExecutorConfig(kind=getattr(args, "executor", "local") or "local", address=getattr(args, "address", None),
                          num_cpus=getattr(args, "num_cpus", 1.0), num_gpus=getattr(args, "num_gpus", 0.0),
                          policy_actor=bool(getattr(args, "policy_actor", False)),
                          actor_cpus=getattr(args, "actor_cpus", 1.0))


def ray_worker_pids(name: str) -> list[int]:
    """PIDs of this machine's Ray worker processes currently running the task ``name`` (their
    process title is ``ray::<name>``)."""
    pids = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/cmdline", "rb") as fh:
                cmd = fh.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if cmd.startswith(f"ray::{name}"):
            pids.append(int(d))
    return pids


__all__ = ["ExecutorConfig", "as_executor", "map_unordered", "ray_init", "iter_chunks", "add_cli_arguments", "from_cli",
           "ray_worker_pids", "KINDS"]
