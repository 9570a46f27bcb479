"""Closed-loop evaluation: play a policy on a suite's episodes, log each episode, score the run.

``run_suite(RunConfig)`` writes into ``out``:

* ``config.json``: the resolved run configuration;
* ``episodes.jsonl``: one line per episode (design.md section 4 log + ``actions``,
  ``step_ms``, ``reasoning``, ``suite``, ``split``, ``task``/``scenario``, ``success``, ...);
* ``gt.json.gz``: the reference locations of the episodes (VLN suites), so that
  ``mobilevla eval metrics --logs out/episodes.jsonl --gt out/gt.json.gz`` recomputes them;
* ``metrics.json``: ``suite_metrics_from_logs`` of the whole log.

Runs are resumable (episodes already in ``episodes.jsonl`` are skipped), seeded (a policy's
randomness is derived from ``seed`` and the episode id, so results do not depend on the number
of workers) and may use several worker processes (``spawn`` context: MuJoCo renderers must not
be forked). Only the parent writes the log.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

from ..tasks.suites import EvalEpisode, after_reset, build_episodes, make_env, score_episode
from ..tasks.vln import sim_to_r2r
from .baselines import as_action, make_policy
from .episode_log import append_jsonl, iter_logged_ids, read_jsonl, write_json_any
from .metrics import suite_metrics_from_logs

LOG_NAME = "episodes.jsonl"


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

    @classmethod
    def from_eval_config(cls, cfg: Any, out: str, **overrides: Any) -> "RunConfig":
        """From the composed config's ``EvalConfig`` (``mobilevla.eval.config``)."""
        kw = dict(policy=cfg.policy, suite=cfg.suite, split=cfg.split, episodes=cfg.episodes, out=out,
                  workers=cfg.workers, seed=cfg.seed, dtw=cfg.dtw, data=cfg.data, max_steps=cfg.max_steps)
        kw.update(overrides)
        return cls(**kw)


def play_episode(env: Any, policy: Any, ep: EvalEpisode, max_steps: int | None = None) -> dict[str, Any]:
    """One closed-loop episode -> its log record (positions in the R2R-CE frame, y up)."""
    obs, info = env.reset(options={"episode": ep.spec})
    after_reset(env)
    if getattr(policy, "needs_env", False):
        policy.bind(env)
    policy.reset(ep)
    infos = [info]
    actions: list[dict[str, Any]] = []
    step_ms: list[float] = []
    reasoning: list[str] = []
    limit = ep.max_steps if max_steps is None else max_steps
    for _ in range(limit):
        t0 = time.perf_counter()
        action, out = as_action(policy.act(obs, info))
        step_ms.append(round((time.perf_counter() - t0) * 1000.0, 3))
        actions.append(action.to_dict())
        if out is not None and out.reasoning:
            reasoning.append(out.reasoning)
        obs, _, terminated, truncated, info = env.step(action)
        infos.append(info)
        if terminated or truncated:
            break
    rec: dict[str, Any] = {
        "episode_id": ep.episode_id,
        "positions": [sim_to_r2r((float(i["position"][0]), float(i["position"][1]), 0.0)) for i in infos],
        "geodesic_distances": [_finite(i["geodesic_distance_m"]) for i in infos],
        "stopped": bool(infos[-1].get("stopped", False)),
        "suite": ep.suite,
        "split": ep.split,
        "steps": len(actions),
        "actions": actions,
        "step_ms": step_ms,
    }
    if reasoning:
        rec["reasoning"] = reasoning
    rec.update(score_episode(ep, infos, env))
    return rec


def _finite(v: Any) -> float:
    v = float(v)
    return v if v == v and v != float("inf") else 1e6  # unreachable -> a large finite distance


# --------------------------------------------------------------------------------------
# Workers
# --------------------------------------------------------------------------------------


def _worker(cfg_dict: dict[str, Any], episodes: list[EvalEpisode], queue: Any) -> None:
    cfg = RunConfig(**cfg_dict)
    try:
        envs: dict[str, Any] = {}
        for ep in episodes:
            env = envs.get(ep.robot)
            if env is None:
                env = envs[ep.robot] = make_env(ep.robot, cfg.image_size, cfg.render)
            policy = make_policy(cfg.policy, seed=cfg.seed, **cfg.policy_options)
            queue.put(("ok", play_episode(env, policy, ep, cfg.max_steps)))
        for env in envs.values():
            env.close()
    except BaseException as e:  # report, then let the parent fail loudly
        import traceback

        queue.put(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
    queue.put(("done", None))


def _run_serial(cfg: RunConfig, todo: Sequence[EvalEpisode], log: Path, progress: bool) -> None:
    envs: dict[str, Any] = {}
    try:
        for k, ep in enumerate(todo):
            env = envs.get(ep.robot)
            if env is None:
                env = envs[ep.robot] = make_env(ep.robot, cfg.image_size, cfg.render)
            policy = make_policy(cfg.policy, seed=cfg.seed, **cfg.policy_options)
            rec = play_episode(env, policy, ep, cfg.max_steps)
            append_jsonl(log, rec)
            if progress:
                print(f"[{k + 1}/{len(todo)}] {ep.episode_id}: {_short(rec)}", file=sys.stderr)
    finally:
        for env in envs.values():
            env.close()


def _run_parallel(cfg: RunConfig, todo: Sequence[EvalEpisode], log: Path, progress: bool) -> None:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    n = min(cfg.workers, len(todo))
    chunks = [list(todo[i::n]) for i in range(n)]
    procs = [ctx.Process(target=_worker, args=(asdict(cfg), c, queue), daemon=True) for c in chunks]
    for p in procs:
        p.start()
    done, k, error = 0, 0, None
    while done < n:
        kind, payload = queue.get()
        if kind == "done":
            done += 1
        elif kind == "error":
            error = error or payload
        else:
            k += 1
            append_jsonl(log, payload)
            if progress:
                print(f"[{k}/{len(todo)}] {payload['episode_id']}: {_short(payload)}", file=sys.stderr)
    for p in procs:
        p.join()
    if error:
        raise RuntimeError(f"an evaluation worker failed:\n{error}")


def _short(rec: dict[str, Any]) -> str:
    return f"steps={rec['steps']} stopped={rec['stopped']} d={rec['geodesic_distances'][-1]:.2f} success={rec.get('success')}"


# --------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------


def run_suite(cfg: RunConfig, progress: bool = False, episodes: Sequence[EvalEpisode] | None = None) -> dict[str, Any]:
    """Play ``cfg.policy`` on the suite, write the logs and ``metrics.json``; return the metrics."""
    if cfg.workers < 1:
        raise ValueError(f"workers must be >= 1, got {cfg.workers}")
    make_policy(cfg.policy, seed=cfg.seed, **cfg.policy_options)  # fail early on a bad name
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    if episodes is None:
        episodes = build_episodes(cfg.suite, cfg.split, cfg.episodes, data=cfg.data)
    ids = [e.episode_id for e in episodes]
    if len(set(ids)) != len(ids):
        raise ValueError("episode ids must be unique within a run")
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n", encoding="utf-8")
    gt = {e.episode_id: {"locations": e.reference} for e in episodes if e.reference is not None}
    if gt:
        write_json_any(out / "gt.json.gz", gt)
    log = out / LOG_NAME
    logged = set(iter_logged_ids(log))
    _drop_torn_tail(log)
    todo = [e for e in episodes if e.episode_id not in logged]
    if progress and logged:
        print(f"resuming: {len(logged)} episodes already logged, {len(todo)} to run", file=sys.stderr)
    if todo:
        if cfg.workers == 1:
            _run_serial(cfg, todo, log, progress)
        else:
            _run_parallel(cfg, todo, log, progress)
    rows = [(w, r) for w, r in read_jsonl(log) if str(r.get("episode_id")) in set(ids)]
    metrics = suite_metrics_from_logs([r for _, r in rows], gt or None, dtw=cfg.dtw, where=[w for w, _ in rows])
    metrics["policy"] = cfg.policy
    metrics["split"] = cfg.split
    write_json_any(out / "metrics.json", metrics)
    return metrics


def _drop_torn_tail(log: Path) -> None:
    """Remove a partial last line left by an interrupted run (so appends start on a fresh line)."""
    if not log.exists():
        return
    data = log.read_bytes()
    if data and not data.endswith(b"\n"):
        cut = data.rfind(b"\n") + 1
        log.write_bytes(data[:cut])
