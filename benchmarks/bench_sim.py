"""Simulator speed: decision steps per second (one control period of physics + 128x128 RGB-D
render + point cloud + labels) beside the raw MuJoCo step and render rate of the same scene,
in the same run; and memory per environment.

    python benchmarks/bench_sim.py [--steps 300] [--robot go2] [--no-record]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))


def rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench(robot: str, steps: int, size: int) -> dict:
    import math

    import mujoco

    from mobilevla.sim.config import SimConfig
    from mobilevla.sim.env import MobileVLAEnv
    from mobilevla.sim.episode import sample_episodes
    from mobilevla.types import TaskAction

    ep = sample_episodes("train", 1, robot, scene_options={"n_rooms": 4}, n_scenes=1)[0]
    env = MobileVLAEnv(SimConfig(image_size=size))
    env.reset(options={"episode": ep})
    w = env.world
    n_sub = int(round(env.config.control_period_s / env.config.physics_timestep_s))
    # raw: mj_step for one control period + mujoco.Renderer RGB and depth passes, same scene
    r = mujoco.Renderer(w.model, size, size)
    r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    t = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(w.model, w.data, n_sub)
        r.update_scene(w.data, camera=w.idx.ego_cam)
        r.render()
        r.enable_depth_rendering()
        r.render()
        r.disable_depth_rendering()
    raw = steps / (time.perf_counter() - t)
    r.close()
    t = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(w.model, w.data, n_sub)
    raw_physics = steps / (time.perf_counter() - t)
    env.reset(options={"episode": ep})
    t = time.perf_counter()
    for k in range(steps):
        _, _, term, trunc, _ = env.step(TaskAction(0.6, 0.0, 0.8 * math.sin(0.1 * k)))
        if term or trunc:
            env.reset(options={"episode": ep})
    decision = steps / (time.perf_counter() - t)
    env.close()
    fast = MobileVLAEnv(SimConfig(render=False))
    fast.reset(options={"episode": ep})
    t = time.perf_counter()
    for k in range(steps):
        fast.step(TaskAction(0.6, 0.0, 0.8 * math.sin(0.1 * k)))
    no_render = steps / (time.perf_counter() - t)
    fast.close()
    # memory per environment: RSS growth for 4 more rendering envs on distinct scenes
    before = rss_mb()
    envs = []
    for ep2 in sample_episodes("train", 4, robot, n_scenes=4, scene_options={"n_rooms": 4}, seed=1):
        e = MobileVLAEnv(SimConfig(image_size=size))
        e.reset(options={"episode": ep2})
        e.step(TaskAction(0.3, 0.0, 0.0))
        envs.append(e)
    mem = (rss_mb() - before) / 4
    for e in envs:
        e.close()
    return {"robot": robot, "decision": decision, "raw": raw, "raw_physics": raw_physics, "no_render": no_render, "mem_mb": mem,
            "ngeom": w.model.ngeom}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--robot", nargs="+", default=["go2", "g1"])
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args()
    os.environ.setdefault("LP_NUM_THREADS", "1")  # one core per environment
    rows = [bench(r, args.steps, args.size) for r in args.robot]
    lines = [
        f"One process, `LP_NUM_THREADS={os.environ['LP_NUM_THREADS']}` (llvmpipe on one core), {args.size}x{args.size} RGB-D, "
        f"4-room scene, {args.steps} steps each. The machine is shared: numbers are noisy; compare within a row.",
        "",
        "| robot | decision steps/s (physics + RGB-D + points + labels) | raw MuJoCo steps/s (mj_step x period + Renderer RGB + depth) | ratio | raw physics only | decision steps/s, render off | memory / env (MB) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['robot']} | {r['decision']:.0f} | {r['raw']:.0f} | {r['decision'] / r['raw']:.0%} | {r['raw_physics']:.0f} | "
                     f"{r['no_render']:.0f} | {r['mem_mb']:.0f} |")
    body = "\n".join(lines)
    print(body)
    if not args.no_record:
        from _results import record

        record("Simulator (bench_sim.py)", "python benchmarks/bench_sim.py", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
