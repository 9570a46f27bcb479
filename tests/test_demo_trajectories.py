"""The demo's first stage (``experiments.episodes.record_trajectories``) on real MuJoCo
episodes: the expert's recordings of quick's training episodes (DART noise and extra stop views
included, the files a direct call with the experiment's options makes) are the same files
whether one process or two spawned workers make them, and a second call keeps what is recorded."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest


def _files(root: Path) -> dict[str, bytes]:
    return {str(f.relative_to(root)): f.read_bytes() for f in sorted(root.rglob("*")) if f.is_file()}


@pytest.mark.slow
def test_expert_rollouts_are_the_same_files_with_spawned_workers(tmp_path):
    from mobilevla.data.simsource import EnvPool, record_episode
    from mobilevla.experiments.episodes import expert_options, record_trajectories, train_episodes
    from mobilevla.experiments.presets import PRESETS

    p = replace(PRESETS["quick"], vln_train={"r2r": 6})  # two tasks of at most 4 episodes: two processes
    one = record_trajectories(p, tmp_path / "one", progress=False, workers=1)
    two = record_trajectories(p, tmp_path / "two", progress=False, workers=2)
    names = [Path(f).name for f in one["trajectories"]]
    assert names == [f"r2r-r2r-{k}" for k in range(1, 7)] == [Path(f).name for f in two["trajectories"]]
    assert one["steps"] == two["steps"] > 6 and one["expert_success"] == two["expert_success"]
    a, b = _files(tmp_path / "one"), _files(tmp_path / "two")
    assert len(a) > 6 * 4 and a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []

    suite, ep = train_episodes(p)[0]  # the expert with the experiment's options, called directly
    pool = EnvPool(p.image_size)
    try:
        record_episode(pool, suite, ep, tmp_path / "direct", expert_options(p))
    finally:
        pool.close()
    assert _files(tmp_path / "direct") == _files(tmp_path / "two" / "r2r-r2r-1")

    stamps = {f: f.stat().st_mtime_ns for f in (tmp_path / "two").rglob("*")}
    again = record_trajectories(p, tmp_path / "two", progress=False, workers=2)
    assert again == two
    assert {f: f.stat().st_mtime_ns for f in (tmp_path / "two").rglob("*")} == stamps


@pytest.mark.slow
def test_runs_share_a_trajectory_store_and_a_larger_run_records_only_the_new_episodes(tmp_path):
    from mobilevla.experiments.pipeline import Pipeline
    from mobilevla.experiments.presets import PRESETS

    p = replace(PRESETS["quick"], vln_train={"r2r": 2}, trajectory_store=str(tmp_path / "store"))
    small = Pipeline(p, tmp_path / "small", progress=False).episodes()
    store = Path(small["trajectories"][0]).parent
    assert store.parent == tmp_path / "store" and store.name.startswith("expert-")
    assert [Path(f).name for f in small["trajectories"]] == ["r2r-r2r-1", "r2r-r2r-2"]
    assert (tmp_path / "small" / "trajectories" / "DONE.json").exists()
    stamps = {f: f.stat().st_mtime_ns for f in store.rglob("*") if f.name != "SETTINGS.json"}

    large = Pipeline(replace(p, vln_train={"r2r": 3}), tmp_path / "large", progress=False).episodes()
    assert large["trajectories"][:2] == small["trajectories"] and Path(large["trajectories"][2]) == store / "r2r-r2r-3"
    assert {f: f.stat().st_mtime_ns for f in stamps} == stamps  # the two recorded before are kept
    assert large["expert_success"] >= small["expert_success"] and large["steps"] > small["steps"]

    other = Pipeline(replace(p, vln_train={"r2r": 1}, expert_stop_views=0), tmp_path / "other", progress=False).episodes()
    assert Path(other["trajectories"][0]).parent != store  # another expert setting, another folder
