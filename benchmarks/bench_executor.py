"""The executor's backends on this machine: episodes per second of the same closed-loop
evaluation run locally and on a local Ray cluster, at 1 and 2 workers, and with the model in
every worker beside one policy actor serving all simulator tasks.

    python benchmarks/bench_executor.py [--checkpoint DIR] [--episodes 8] [--max-steps 6]

Without ``--checkpoint`` a tiny random-init checkpoint is built (the tests' one: 32 px, 8 new
tokens). Rows: a checkpoint played in lockstep (``--batch`` episodes a task) on each backend,
and the ``forward`` baseline (no model: what is left is the executor's own cost), whose
per-episode difference between Ray and local is Ray's per-episode overhead. ``ray.init`` (a
fresh local cluster) is timed apart. Every backend's logs are checked to be the same as the
local one's (timings aside).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

TIMING = ("step_ms", "policy_ms")


def tiny_checkpoint(out: Path) -> str:
    import torch

    from mobilevla.config import load_config
    from mobilevla.demo import DEMO_MODEL
    from mobilevla.model import MobileVLAPolicy

    torch.manual_seed(0)
    cfg = load_config("tiny", overrides=[*DEMO_MODEL, "model.max_new_tokens=8", "model.image_size=32"])
    corpus = ["<think>the goal is not in view yet, so I walk on</think><answer>move forward 25 cm</answer>",
              "<think>I have reached the goal, so I stop.</think><answer>stop</answer>"] * 20
    return str(MobileVLAPolicy.build(cfg, corpus=corpus).save_pretrained(out / "final"))


def logs(out: Path) -> dict:
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    return {r["episode_id"]: {k: v for k, v in r.items() if k not in TIMING} for r in rows}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--max-steps", type=int, default=6)
    ap.add_argument("--batch", type=int, default=2, help="episodes a task (lockstep)")
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args()
    from mobilevla.demo import PRESETS, tiny_vln_episodes
    from mobilevla.eval.model_policy import run_checkpoint
    from mobilevla.eval.runner import RunConfig, run_suite
    from mobilevla.executor import ExecutorConfig, ray_init

    tmp = Path(tempfile.mkdtemp(prefix="bench-executor-"))
    ckpt = args.checkpoint or tiny_checkpoint(tmp / "ck")
    eps = tiny_vln_episodes("r2r", "val_unseen", args.episodes, PRESETS["smoke"])
    t0 = time.perf_counter()
    ray_init(num_cpus=os.cpu_count() or 2, include_dashboard=False, object_store_memory=100 * 1024**2)
    init_s = time.perf_counter() - t0
    cpus = os.cpu_count() or 2
    model_rows = [
        ("local, 1 worker (in process)", 1, "local"),
        ("local, 2 workers (spawn), a model copy each", 2, "local"),
        ("ray, 1 task in flight, model in the worker", 1, ExecutorConfig(kind="ray")),
        ("ray, 2 tasks in flight, a model copy each", 2, ExecutorConfig(kind="ray")),
        ("ray, 2 simulator tasks + 1 policy actor", 2, ExecutorConfig(kind="ray", policy_actor=True, num_cpus=cpus / 3,
                                                                    actor_cpus=cpus / 3)),
    ]
    res = []
    ref = None

    def timed(fn, out: Path) -> tuple[float, dict]:
        shutil.rmtree(out, ignore_errors=True)
        t = time.perf_counter()
        fn(out)
        return time.perf_counter() - t, logs(out)

    for name, workers, ex in model_rows:
        def play(out, workers=workers, ex=ex):
            run_checkpoint(ckpt, out=out, episodes=eps, batch=args.batch, max_steps=args.max_steps, image_size=32, trace=False,
                           workers=workers, executor=ex)
        cold, lg = timed(play, tmp / "cold")
        warm, lg2 = timed(play, tmp / "warm")
        ref = ref or lg
        res.append(("checkpoint", name, workers, cold, warm, sum(r["steps"] for r in lg.values()), lg == ref and lg2 == ref))
        print(f"{name}: {cold:.1f} s cold, {warm:.1f} s warm", file=sys.stderr, flush=True)
    base_eps = 4 * args.episodes
    base = {}
    bref = None
    for name, workers, ex in (("local, 1 worker (in process)", 1, "local"), ("local, 2 workers (spawn)", 2, "local"),
                              ("ray, 1 task in flight", 1, ExecutorConfig(kind="ray")), ("ray, 2 tasks in flight", 2, ExecutorConfig(kind="ray"))):
        def play(out, workers=workers, ex=ex):
            run_suite(RunConfig(policy="forward", suite="r2r", split="val_unseen", episodes=base_eps, max_steps=20, out=str(out),
                                workers=workers), executor=ex)
        cold, lg = timed(play, tmp / "cold")
        warm, lg2 = timed(play, tmp / "warm")
        bref = bref or lg
        base[name] = warm
        res.append(("forward", name, workers, cold, warm, sum(r["steps"] for r in lg.values()), lg == bref and lg2 == bref))
        print(f"forward, {name}: {cold:.1f} s cold, {warm:.1f} s warm", file=sys.stderr, flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    over1 = (base["ray, 1 task in flight"] - base["local, 1 worker (in process)"]) / base_eps * 1000
    lines = [
        f"{args.episodes} tiny R2R episodes ({args.max_steps} steps at most) of a tiny random-init checkpoint, lockstep "
        f"{args.batch} episodes a task, 32 px; the forward baseline on {base_eps} episodes (20 steps), one episode a task. "
        f"Ray: a fresh local cluster of this machine, `ray.init` {init_s:.1f} s (in no row). Each setting is run twice: "
        "*cold* is the first run (worker processes start: torch import, model load, MuJoCo; the policy actor is made "
        "anew in both runs), *warm* the second (Ray keeps its workers and their cached model between runs; the local pool "
        "is spawned anew by every run, so its warm run is cold again). The machine's 2 cores are shared with other jobs.",
        "",
        "| policy | backend | workers | cold wall (s) | warm wall (s) | warm episodes/s | warm decisions/s | logs = local |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for pol, name, w, cold, warm, steps, same in res:
        n = args.episodes if pol == "checkpoint" else base_eps
        lines.append(f"| {pol} | {name} | {w} | {cold:.1f} | {warm:.1f} | {n / warm:.2f} | {steps / warm:.1f} | "
                     f"{'yes' if same else 'NO'} |")
    lines += [
        "",
        f"Ray's own cost per episode (forward baseline, warm, Ray at 1 task in flight minus this process): {over1:.0f} ms "
        "(a task's submission, scheduling and its records' return).",
        "",
        "Expected scaling on N nodes of c cores (the arithmetic): a task is a chunk of B episodes and takes t_chunk on "
        "num_cpus cores (model and simulator); with a model copy per worker a node runs c/num_cpus tasks at once, so "
        "throughput ≈ N · (c/num_cpus) · B / t_chunk episodes/s, after a fixed start of ≈ ray.init + one worker start "
        "(≈ the cold-minus-warm gap above) per node. Example: 8 nodes × 16 cores, num_cpus 1, B 16, t_chunk 60 s → "
        "8·16·16/60 ≈ 34 episodes/s: VLN-CE val-unseen's 1,839 episodes in under a minute after the start, plus the "
        "Ray overhead above (× 1,839, spread over 128 workers: negligible). With one policy actor on a GPU the simulators "
        "scale the same way while the actor serves up to N·(c/num_cpus)·B rows per decision step; it keeps up while one "
        "batched call (about flat in the rows until the GPU is full) is shorter than a simulator step of a chunk, and "
        "beyond that more nodes only queue at the actor: add one actor per GPU. On this 2-core machine the simulator "
        "tasks and the actor share the two cores, so the actor row shows its overhead (observations sent every step, the "
        "actor's start) and none of its gain.",
    ]
    body = "\n".join(lines)
    print(body)
    if not args.no_record:
        from _results import record

        record("Executor: local vs Ray (bench_executor.py)",
               f"python benchmarks/bench_executor.py --episodes {args.episodes} --max-steps {args.max_steps} --batch {args.batch}", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
