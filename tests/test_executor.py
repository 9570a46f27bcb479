"""The executor's backends on a real local Ray cluster (2 CPUs) and real MuJoCo episodes: the
same per-episode logs as the local backend (a checkpoint, with a model copy per worker and with
one policy actor; a baseline through the CLI with --address; the data engine's expert
rollouts), and a Ray worker killed mid-run has its episodes rerun, none logged twice."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

ray = pytest.importorskip("ray")

TIMING = ("step_ms", "policy_ms")


@pytest.fixture(scope="module")
def cluster():
    from mobilevla.executor import ray_init

    ray_init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 1024**2)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="module")
def ckpt(lockstep_ckpt):
    return lockstep_ckpt


def logs(out):
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    by_id = {r["episode_id"]: {k: v for k, v in r.items() if k not in TIMING} for r in rows}
    assert len(by_id) == len(rows), "an episode was logged twice"
    return by_id


@pytest.mark.slow
def test_checkpoint_logs_are_the_same_on_local_and_ray(cluster, ckpt, tmp_path):
    from mobilevla.experiments.episodes import tiny_vln_episodes
    from mobilevla.experiments.presets import PRESETS
    from mobilevla.eval.model_policy import run_checkpoint
    from mobilevla.executor import ExecutorConfig

    eps = tiny_vln_episodes("r2r", "val_unseen", 4, PRESETS["smoke"])
    kw = dict(episodes=eps, batch=2, max_steps=3, image_size=32, trace=False)
    m_local = run_checkpoint(ckpt, out=tmp_path / "local", **kw)
    m_ray = run_checkpoint(ckpt, out=tmp_path / "ray", workers=2, executor="ray", **kw)
    m_actor = run_checkpoint(ckpt, out=tmp_path / "actor", executor=ExecutorConfig(kind="ray", policy_actor=True, num_cpus=0.5,
                                                                                   actor_cpus=0.5), **kw)
    local = logs(tmp_path / "local")
    assert len(local) == 4 and sum(r["steps"] for r in local.values()) > 4
    assert logs(tmp_path / "ray") == local
    assert logs(tmp_path / "actor") == local
    for m in (m_ray, m_actor):
        assert {k: m[k] for k in ("SR", "NE", "SPL", "nDTW")} == {k: m_local[k] for k in ("SR", "NE", "SPL", "nDTW")}


def test_eval_run_cli_on_a_running_cluster_matches_local(cluster, tmp_path):
    base = [sys.executable, "-m", "mobilevla.cli", "eval", "run", "--policy", "random", "--suite", "r2r", "--split", "val_unseen",
            "--episodes", "3", "--max-steps", "15", "--seed", "3"]
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    for name, extra in (("local", []), ("ray", ["--executor", "ray", "--address", cluster, "--workers", "2"])):
        r = subprocess.run(base + ["--out", str(tmp_path / name)] + extra, capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
    assert logs(tmp_path / "ray") == logs(tmp_path / "local")
    cfg = json.loads((tmp_path / "ray" / "config.json").read_text())
    assert cfg["executor"]["kind"] == "ray" and cfg["executor"]["address"] == cluster


def test_a_killed_ray_worker_has_its_episodes_rerun_and_logged_once(cluster, tmp_path):
    from mobilevla.eval.runner import RunConfig, run_suite
    from mobilevla.executor import ray_worker_pids

    kw = dict(policy="oracle", suite="r2r", split="val_unseen", episodes=6, max_steps=60)
    run_suite(RunConfig(out=str(tmp_path / "local"), **kw))
    killed: list[int] = []

    def kill_one():
        deadline = time.time() + 120
        while time.time() < deadline and not killed:
            pids = ray_worker_pids("play_chunk")
            if pids:
                time.sleep(0.3)  # let it get into its episode
                try:
                    os.kill(pids[0], signal.SIGKILL)
                    killed.append(pids[0])
                except ProcessLookupError:
                    continue
            time.sleep(0.05)

    t = threading.Thread(target=kill_one)
    t.start()
    run_suite(RunConfig(out=str(tmp_path / "ray"), workers=2, **kw), executor="ray")
    t.join()
    assert killed, "no Ray worker was seen running a chunk"
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)
    assert logs(tmp_path / "ray") == logs(tmp_path / "local")


@pytest.mark.slow
def test_expert_rollouts_are_the_same_on_local_and_ray(cluster, tmp_path):
    from mobilevla.data.simsource import record_preset

    a = record_preset("smoke", tmp_path / "local", episodes=1, progress=False, include_failed=True)
    b = record_preset("smoke", tmp_path / "ray", episodes=1, progress=False, include_failed=True, executor="ray", workers=2, chunk=1)
    assert [f.name for f in a] == [f.name for f in b] and len(a) >= 2
    for fa, fb in zip(a, b):
        ta, tb = (json.loads((f / "trajectory.json").read_text()) for f in (fa, fb))
        assert ta == tb
        assert sorted(p.name for p in (fa / "rgb").iterdir()) == sorted(p.name for p in (fb / "rgb").iterdir())


@pytest.mark.slow
def test_dagger_rollouts_are_the_same_on_local_and_ray(cluster, ckpt, tmp_path):
    from mobilevla.experiments.episodes import tiny_vln_episodes
    from mobilevla.experiments.presets import PRESETS
    from mobilevla.eval.rollouts import record_policy_rollouts

    eps = tiny_vln_episodes("r2r", "train", 2, PRESETS["smoke"])
    kw = dict(beta=0.5, seed=1, batch=1, image_size=32, max_steps=3)
    a = record_policy_rollouts(ckpt, eps, tmp_path / "local", **kw)
    b = record_policy_rollouts(ckpt, eps, tmp_path / "ray", executor="ray", workers=2, **kw)
    assert len(a) == len(b) == 2
    for fa, fb in zip(a, b):
        ta, tb = (json.loads((tmp_path / d / "trajectory.json").read_text()) for d in (fa, fb))
        assert ta["source"] == "policy-rollout" and ta == tb
