"""Closed-loop evaluation: play a policy on a suite's episodes, log each episode, score the run.

``run_suite(RunConfig)`` writes into ``out``:

* ``config.json``: the resolved run configuration;
* ``episodes.jsonl``: one line per episode (design.md section 4 log + ``actions``,
  ``step_ms``, ``reasoning``, ``suite``, ``split``, ``task``/``scenario``, ``success``,
  ``collisions``, ``scene`` (seed and options), ``goal_xy``, ``instruction``, ...);
* ``gt.json.gz``: the reference locations of the episodes (VLN suites), so that
  ``mobilevla eval metrics --logs out/episodes.jsonl --gt out/gt.json.gz`` recomputes them;
* ``metrics.json``: ``suite_metrics_from_logs`` of the whole log.

Any registered policy (``eval.baselines``) is played the same way. In this process (one
worker, the local executor) every episode still to run is one task: a policy with
``act_batch`` plays them in lockstep (``play_batch``: one batched decision per step over
``batch_envs`` slots, each refilled with the next episode as its episode ends, so the calls
stay full), any other plays one episode at a time with a fresh policy (``play_episode``); each
record is logged as soon as it and every episode before it have ended. With several workers
or a Ray cluster the episodes are cut into chunks of ``batch_envs``, and each chunk is one task
of the executor (``mobilevla.executor``) that returns the chunk's log records.

Runs are resumable (episodes already in ``episodes.jsonl`` are skipped), seeded (a policy's
randomness is derived from ``seed`` and the episode id, so results do not depend on the number
of workers, the chunking or the executor). Only the caller writes the log: a worker that dies
mid-chunk leaves nothing of its chunk behind, and the chunk is run again (Ray retries it; a
local run resumes on the next call). ``run_checkpoint``
(``eval.model_policy``) is this runner with the ``checkpoint`` policy on rendering envs.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from ..tasks.suites import EvalEpisode, after_reset, build_episodes, make_env, score_episode
from ..tasks.vln import sim_to_r2r
from .baselines import as_action, make_policy
from .episode_log import append_jsonl, iter_logged_ids, read_jsonl, write_json_any
from .metrics import suite_metrics_from_logs

LOG_NAME = "episodes.jsonl"
RESUME_KEYS = ("policy", "suite", "split", "seed", "data", "max_steps", "policy_options")  # must match to resume
RUNTIME_OPTIONS = ("threads", "trace_dir", "save_frames")  # policy options that may change between a run and its resume


@dataclass
class RunConfig:
    policy: str = "oracle"
    suite: str = "r2r"  # r2r | rxr | quard | g1
    split: str = "val_unseen"
    episodes: int | None = None  # None: the suite's default (VLN 20, QUARD 25 per task, G1 10 per task)
    out: str = "runs/eval"
    workers: int = 1
    seed: int = 0
    dtw: str = "fast"
    data: str | None = None  # an R2R-CE/RxR-CE episode file instead of generated episodes
    max_steps: int | None = None
    policy_options: dict[str, Any] = field(default_factory=dict)
    image_size: int = 64
    render: bool = False  # baselines read no pixels; a model policy needs rendering on
    batch_envs: int = 1  # episodes played in lockstep (one env each) when the policy has act_batch
    # in this process, refill a lockstep slot with the next episode as soon as its episode ends;
    # False: chunks of batch_envs episodes, each played to its end before the next starts (the
    # baseline of benchmarks/bench_eval.py; the actions are the same, only the time differs)
    refill: bool = True

    @classmethod
    def from_eval_config(cls, cfg: Any, out: str, **overrides: Any) -> "RunConfig":
        """From the composed config's ``EvalConfig`` (``mobilevla.eval.config``)."""
        kw = dict(policy=cfg.policy, suite=cfg.suite, split=cfg.split, episodes=cfg.episodes, out=out,
                  workers=cfg.workers, seed=cfg.seed, dtw=cfg.dtw, data=cfg.data, max_steps=cfg.max_steps)
        kw.update(overrides)
        return cls(**kw)


class _Rollout:
    """One episode being played: its env, the steps so far, and its log record at the end."""

    def __init__(self, env: Any, ep: EvalEpisode, max_steps: int | None):
        self.env, self.ep = env, ep
        self.obs, info = env.reset(options={"episode": ep.spec})
        after_reset(env)
        self.info = info
        self.infos = [info]
        self.actions: list[dict[str, Any]] = []
        self.step_ms: list[float] = []
        self.reasoning: list[str] = []  # one entry per step ("" for policies that write none)
        self.deferred_stops: list[int] = []  # steps at which a stop awaited its confirmation (history.StopConfirmation)
        self.committed_turns: list[int] = []  # steps whose turn on the spot kept the direction under way (history.TurnCommitment)
        self.talks = False  # the policy returned PolicyOutput (its reasoning is logged, even if empty)
        self.policy_ms: list[dict[str, float]] = []
        self.limit = ep.max_steps if max_steps is None else max_steps
        self.done = self.limit <= 0

    def apply(self, out: Any, ms: float) -> None:
        action, po = as_action(out)
        self.step_ms.append(round(ms, 3))
        self.actions.append(action.to_dict())
        self.reasoning.append(po.reasoning if po is not None else "")
        self.talks = self.talks or po is not None
        if po is not None and po.deferred_stop:
            self.deferred_stops.append(len(self.actions) - 1)
        if po is not None and po.committed_turn:
            self.committed_turns.append(len(self.actions) - 1)
        self.policy_ms.append(dict(po.timing_ms) if po is not None else {})
        self.obs, _, terminated, truncated, self.info = self.env.step(action)
        self.infos.append(self.info)
        self.done = terminated or truncated or len(self.actions) >= self.limit

    def record(self) -> dict[str, Any]:
        ep, infos, env = self.ep, self.infos, self.env
        rec: dict[str, Any] = {
            "episode_id": ep.episode_id,
            "positions": [sim_to_r2r((float(i["position"][0]), float(i["position"][1]), 0.0)) for i in infos],
            "geodesic_distances": [_finite_geodesic(env, i) for i in infos],
            "stopped": bool(infos[-1].get("stopped", False)),
            "suite": ep.suite,
            "split": ep.split,
            "steps": len(self.actions),
            "actions": self.actions,
            "step_ms": self.step_ms,
            "collisions": sum(bool(i.get("collided")) for i in infos[1:]),  # steps whose motion was blocked
        }
        spec = ep.spec
        if getattr(spec, "scene_seed", None) is not None:  # the scene, for its bird's-eye view (eval.browser)
            rec["scene"] = {"seed": int(spec.scene_seed), "options": dict(spec.scene_options)}
        if getattr(spec, "goal_xy", None) is not None:
            rec["goal_xy"] = [float(v) for v in spec.goal_xy]  # simulator frame (x, y), m
        if ep.instruction:
            rec["instruction"] = ep.instruction
        if self.talks or any(self.reasoning):
            rec["reasoning"] = self.reasoning  # aligned with actions, step by step
        if any(self.policy_ms):
            rec["policy_ms"] = self.policy_ms
        if self.deferred_stops:
            rec["deferred_stops"] = self.deferred_stops
        if self.committed_turns:
            rec["committed_turns"] = self.committed_turns
        rec.update(score_episode(ep, infos, env))
        return rec


def play_episode(env: Any, policy: Any, ep: EvalEpisode, max_steps: int | None = None) -> dict[str, Any]:
    """One closed-loop episode -> its log record (positions in the R2R-CE frame, y up)."""
    ro = _Rollout(env, ep, max_steps)
    if getattr(policy, "needs_env", False):
        policy.bind(env)
    policy.reset(ep)
    while not ro.done:
        t0 = time.perf_counter()
        out = policy.act(ro.obs, ro.info)
        ro.apply(out, (time.perf_counter() - t0) * 1000.0)
    return ro.record()


def play_batch(envs: Sequence[Any], policy: Any, eps: Sequence[EvalEpisode], max_steps: int | None = None,
               on_record: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Several episodes in lockstep, one env each, with one ``policy.act_batch(observations,
    infos)`` call per step over the episodes still running (batched model inference). With fewer
    envs than episodes the envs are slots: when an episode ends, its env starts the next episode
    of ``eps``, so every call stays full until the queue runs out (a batch-invariant policy, as
    ``CheckpointPolicy``, decides the same whichever rows share its call). ``policy.reset(ep)``
    is called as an episode starts and ``policy.release([id])`` (where the policy has it) as it
    ends. Each record is ``play_episode``'s, with ``step_ms`` the call's decision time (what each
    of its rows waited for), plus ``batch`` (the slots). Records come back in the order of
    ``eps``; ``on_record`` receives each one as soon as it and all before it have ended."""
    if not envs:
        raise ValueError("play_batch needs at least one env")
    slots = list(envs[:len(eps)])
    release = getattr(policy, "release", None)
    queue = iter(enumerate(eps))
    running: list[tuple[int, _Rollout]] = []
    done: dict[int, dict[str, Any]] = {}
    flushed = 0

    def start(env: Any) -> None:
        nxt = next(queue, None)
        if nxt is not None:
            k, ep = nxt
            policy.reset(ep)
            running.append((k, _Rollout(env, ep, max_steps)))

    for env in slots:
        start(env)
    while running:
        ended = [(k, r) for k, r in running if r.done]
        running = [(k, r) for k, r in running if not r.done]
        for k, r in ended:
            done[k] = dict(r.record(), batch=len(slots))
            if release is not None:
                release([r.ep.episode_id])
            start(r.env)
        while flushed in done and on_record is not None:
            on_record(done[flushed])
            flushed += 1
        live = [r for _, r in running if not r.done]
        if not live:
            continue
        t0 = time.perf_counter()
        outs = list(policy.act_batch([r.obs for r in live], [r.info for r in live]))
        if len(outs) != len(live):
            raise ValueError(f"act_batch returned {len(outs)} actions for {len(live)} observations")
        ms = (time.perf_counter() - t0) * 1000.0
        for r, out in zip(live, outs):
            r.apply(out, ms)
    return [done[k] for k in range(len(eps))]


def _finite_geodesic(env: Any, info: dict[str, Any]) -> float:
    """The step's geodesic distance to the goal. Where the simulator reports infinity (the robot
    stands in free space the inflated grid does not connect to the goal, e.g. after sliding into
    a pocket), use the distance from the nearest grid cell connected to the goal plus the
    straight offset to it, so that NE stays a distance in metres."""
    v = float(info["geodesic_distance_m"])
    if math.isfinite(v):
        return v
    if not hasattr(env, "navgrid"):  # the Habitat backend: no grid to fall back on
        return float(info.get("euclidean_distance_m", 1e6))
    import numpy as np

    grid = env.navgrid
    field = grid.distance_field(env.goal_xy)  # [H, W] metres, inf where unconnected
    ok = np.argwhere(np.isfinite(field))
    if len(ok) == 0:
        raise RuntimeError(f"episode {info.get('episode_id')}: the goal is unreachable from everywhere")
    x, y = float(info["position"][0]), float(info["position"][1])
    centres = np.stack([grid.origin[0] + (ok[:, 1] + 0.5) * grid.resolution, grid.origin[1] + (ok[:, 0] + 0.5) * grid.resolution], 1)
    k = int(np.argmin(np.hypot(centres[:, 0] - x, centres[:, 1] - y)))
    return float(field[ok[k, 0], ok[k, 1]] + math.hypot(centres[k, 0] - x, centres[k, 1] - y))


# --------------------------------------------------------------------------------------
# Chunks: what one task of the executor plays
# --------------------------------------------------------------------------------------


class _EnvPool:
    """The envs of one process, reused across chunks (one list per robot, render, image size)."""

    def __init__(self) -> None:
        self.envs: dict[tuple[str, int, bool], list[Any]] = {}

    def get(self, robot: str, n: int, image_size: int, render: bool) -> list[Any]:
        have = self.envs.setdefault((robot, int(image_size), bool(render)), [])
        while len(have) < n:
            have.append(make_env(robot, image_size, render))
        return have[:n]

    def close(self) -> None:
        envs, self.envs = self.envs, {}
        for group in envs.values():
            for env in group:
                env.close()


_POOL = _EnvPool()  # a worker's envs live as long as the worker (closing them at exit would race EGL's own teardown)


def play_chunk(episodes: Sequence[EvalEpisode], cfg_dict: dict[str, Any], server: Any = None,
               on_record: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """One task: play ``episodes`` with the run's policy; returns their log records (the
    lockstep groups' order: one group per robot, ``batch_envs`` slots each, see ``play_batch``).
    ``server``: a Ray policy actor (``eval.policy_server``) that decides for this chunk instead
    of a local policy copy; ``on_record``: called with each record as soon as it is final."""
    cfg = RunConfig(**cfg_dict)
    if server is not None:
        from .policy_server import RemotePolicy

        policy = RemotePolicy(server)
    else:
        policy = make_policy(cfg.policy, seed=cfg.seed, **cfg.policy_options)
    render = cfg.render or bool(getattr(policy, "needs_render", False))
    if not hasattr(policy, "act_batch"):
        recs = []
        for ep in episodes:
            policy = make_policy(cfg.policy, seed=cfg.seed, **cfg.policy_options)
            recs.append(play_episode(_POOL.get(ep.robot, 1, cfg.image_size, render)[0], policy, ep, cfg.max_steps))
            if on_record is not None:
                on_record(recs[-1])
        return recs
    groups: dict[str, list[EvalEpisode]] = {}
    for ep in episodes:
        groups.setdefault(ep.robot, []).append(ep)
    recs = []
    for robot, eps in groups.items():
        envs = _POOL.get(robot, min(len(eps), max(1, cfg.batch_envs)), cfg.image_size, render)
        recs += play_batch(envs, policy, eps, cfg.max_steps, on_record=on_record)
    return recs


def _chunk_size(cfg: RunConfig, policy: Any) -> int:
    return max(1, cfg.batch_envs) if hasattr(policy, "act_batch") else 1


def _task_config(cfg: RunConfig) -> dict[str, Any]:
    """The configuration a task receives: paths made absolute (a worker's working directory,
    on another node above all, is not the caller's)."""
    d = asdict(cfg)
    opts = dict(d["policy_options"])
    for k in ("checkpoint", "trace_dir"):
        if isinstance(opts.get(k), str) and opts[k]:
            opts[k] = str(Path(opts[k]).resolve())
    d["policy_options"] = opts
    return d


def _short(rec: dict[str, Any]) -> str:
    return f"steps={rec['steps']} stopped={rec['stopped']} d={rec['geodesic_distances'][-1]:.2f} success={rec.get('success')}"


# --------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------


def run(cfg: RunConfig, episodes: Sequence[EvalEpisode] | None = None, *, progress: bool = False, executor: Any = None,
        extra_metrics: dict[str, Any] | None = None) -> dict[str, Any]:
    """Play ``cfg.policy`` on ``episodes`` (default: the suite's), write the run's files into
    ``cfg.out`` and return the metrics. ``executor``: ``mobilevla.executor.ExecutorConfig``
    (or ``"local"`` / ``"ray"``; default local, ``cfg.workers`` processes)."""
    from ..executor import as_executor, iter_chunks, map_unordered

    ex = as_executor(executor)
    if cfg.workers < 1:
        raise ValueError(f"workers must be >= 1, got {cfg.workers}")
    # fail early on a bad name or checkpoint (threads: the workers', not this process's)
    probe = make_policy(cfg.policy, seed=cfg.seed, **{k: v for k, v in cfg.policy_options.items() if k != "threads"})
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    if episodes is None:
        episodes = build_episodes(cfg.suite, cfg.split, cfg.episodes, data=cfg.data)
    episodes = list(episodes)
    ids = [e.episode_id for e in episodes]
    if len(set(ids)) != len(ids):
        raise ValueError("episode ids must be unique within a run")
    prev = out / "config.json"
    if prev.exists() and (out / LOG_NAME).exists():
        old = json.loads(prev.read_text(encoding="utf-8"))
        diff = [k for k in RESUME_KEYS if _resume_key(old.get(k), k) != _resume_key(asdict(cfg).get(k), k)]
        if diff:
            raise ValueError(
                f"{out} holds a run with different {', '.join(f'{k}={old.get(k)!r}' for k in diff)}; "
                "use another --out (resuming would mix two runs in one log)"
            )
    prev.write_text(json.dumps({**asdict(cfg), "executor": ex.to_dict()}, indent=2) + "\n", encoding="utf-8")
    gt = {e.episode_id: {"locations": e.reference} for e in episodes if e.reference is not None}
    if gt:
        write_json_any(out / "gt.json.gz", gt)
    log = out / LOG_NAME
    logged = set(iter_logged_ids(log))
    _drop_torn_tail(log)
    todo = [e for e in episodes if e.episode_id not in logged]
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if progress else (lambda m: None)
    if logged:
        say(f"resuming: {len(logged)} episodes already logged, {len(todo)} to run")
    if todo:
        chunk_size = _chunk_size(cfg, probe)
        task_cfg = _task_config(cfg)
        task_cfg["render"] = cfg.render or bool(getattr(probe, "needs_render", False))  # also for a policy actor's tasks
        server = None
        if ex.policy_actor and hasattr(probe, "act_batch"):
            from .policy_server import start_policy_server

            server = start_policy_server(task_cfg, ex)
        del probe
        in_process = cfg.workers == 1 and ex.kind == "local"
        k = 0

        def write(rec: dict[str, Any]) -> None:
            nonlocal k
            k += 1
            append_jsonl(log, rec)
            say(f"[{k}/{len(todo)}] {rec['episode_id']}: {_short(rec)}")

        try:
            if in_process and server is None and cfg.refill:
                # one task over every episode: the lockstep slots are refilled as episodes end,
                # and each record is logged as soon as it is final (in episode order)
                play_chunk(todo, task_cfg, None, on_record=write)
            else:
                chunks = iter_chunks(todo, chunk_size)
                for recs in map_unordered(play_chunk, chunks, workers=cfg.workers, executor=ex, extra=(task_cfg, server)):
                    for rec in recs:
                        write(rec)
        except Exception as e:
            if in_process:
                raise
            raise RuntimeError(f"an evaluation worker failed: {type(e).__name__}: {e}") from e
        finally:
            if in_process:
                _POOL.close()  # this process's envs (a worker's live as long as the worker)
            if server is not None:
                from .policy_server import stop_policy_server

                stop_policy_server(server)
    want = set(ids)
    rows = [(w, r) for w, r in read_jsonl(log) if str(r.get("episode_id")) in want]
    metrics = suite_metrics_from_logs([r for _, r in rows], gt or None, dtw=cfg.dtw, where=[w for w, _ in rows])
    metrics["policy"] = cfg.policy
    metrics["split"] = cfg.split
    metrics.update(extra_metrics or {})
    write_json_any(out / "metrics.json", metrics)
    return metrics


def run_suite(cfg: RunConfig, progress: bool = False, episodes: Sequence[EvalEpisode] | None = None, *,
              executor: Any = None) -> dict[str, Any]:
    """Play ``cfg.policy`` on the suite, write the logs and ``metrics.json``; return the metrics."""
    return run(cfg, episodes, progress=progress, executor=executor)


def _resume_key(v: Any, k: str) -> Any:
    if k == "policy_options" and isinstance(v, dict):
        return {kk: vv for kk, vv in v.items() if kk not in RUNTIME_OPTIONS}
    return v


def _drop_torn_tail(log: Path) -> None:
    """Remove a partial last line left by an interrupted run (so appends start on a fresh line)."""
    if not log.exists():
        return
    data = log.read_bytes()
    if data and not data.endswith(b"\n"):
        cut = data.rfind(b"\n") + 1
        log.write_bytes(data[:cut])
