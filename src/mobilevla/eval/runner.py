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
import math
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
RESUME_KEYS = ("policy", "suite", "split", "seed", "data", "max_steps", "policy_options")  # must match to resume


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
    batch_envs: int = 1  # > 1: play this many episodes in lockstep when the policy has act_batch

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
        self.policy_ms: list[dict[str, float]] = []
        self.limit = ep.max_steps if max_steps is None else max_steps
        self.done = self.limit <= 0

    def apply(self, out: Any, ms: float) -> None:
        action, po = as_action(out)
        self.step_ms.append(round(ms, 3))
        self.actions.append(action.to_dict())
        self.reasoning.append(po.reasoning if po is not None else "")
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
        }
        if any(self.reasoning):
            rec["reasoning"] = self.reasoning  # aligned with actions, step by step
        if any(self.policy_ms):
            rec["policy_ms"] = self.policy_ms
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


def play_batch(envs: Sequence[Any], policy: Any, eps: Sequence[EvalEpisode], max_steps: int | None = None) -> list[dict[str, Any]]:
    """Several episodes in lockstep, one env each, with one ``policy.act_batch(observations,
    infos)`` call per step over the episodes still running (batched model inference).
    ``policy.reset(ep)`` is called for every episode first; ``step_ms`` is the batch time
    divided by the batch size."""
    if len(envs) < len(eps):
        raise ValueError(f"play_batch needs one env per episode: {len(envs)} envs for {len(eps)} episodes")
    rollouts = [_Rollout(env, ep, max_steps) for env, ep in zip(envs, eps)]
    for ep in eps:
        policy.reset(ep)
    while True:
        live = [r for r in rollouts if not r.done]
        if not live:
            break
        t0 = time.perf_counter()
        outs = list(policy.act_batch([r.obs for r in live], [r.info for r in live]))
        if len(outs) != len(live):
            raise ValueError(f"act_batch returned {len(outs)} actions for {len(live)} observations")
        ms = (time.perf_counter() - t0) * 1000.0 / len(live)
        for r, out in zip(live, outs):
            r.apply(out, ms)
    return [r.record() for r in rollouts]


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
    envs: dict[str, list[Any]] = {}
    done = 0

    def get_envs(robot: str, n: int) -> list[Any]:
        have = envs.setdefault(robot, [])
        while len(have) < n:
            have.append(make_env(robot, cfg.image_size, cfg.render))
        return have[:n]

    try:
        policy = make_policy(cfg.policy, seed=cfg.seed, **cfg.policy_options)
        batched = cfg.batch_envs > 1 and hasattr(policy, "act_batch")
        step = cfg.batch_envs if batched else 1
        for k in range(0, len(todo), step):
            chunk = list(todo[k:k + step])
            if batched and len({e.robot for e in chunk}) == 1:
                recs = play_batch(get_envs(chunk[0].robot, len(chunk)), policy, chunk, cfg.max_steps)
            else:
                recs = []
                for e in chunk:
                    policy = make_policy(cfg.policy, seed=cfg.seed, **cfg.policy_options)
                    recs.append(play_episode(get_envs(e.robot, 1)[0], policy, e, cfg.max_steps))
            for rec in recs:
                append_jsonl(log, rec)
                done += 1
                if progress:
                    print(f"[{done}/{len(todo)}] {rec['episode_id']}: {_short(rec)}", file=sys.stderr)
    finally:
        for group in envs.values():
            for env in group:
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
    prev = out / "config.json"
    if prev.exists() and (out / LOG_NAME).exists():
        old = json.loads(prev.read_text(encoding="utf-8"))
        diff = [k for k in RESUME_KEYS if old.get(k) != asdict(cfg).get(k)]
        if diff:
            raise ValueError(
                f"{out} holds a run with different {', '.join(f'{k}={old.get(k)!r}' for k in diff)}; "
                "use another --out (resuming would mix two runs in one log)"
            )
    prev.write_text(json.dumps(asdict(cfg), indent=2) + "\n", encoding="utf-8")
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
