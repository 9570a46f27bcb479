"""Suite episode sets: sizes, determinism, split separation, step limits."""

from __future__ import annotations

import pytest

from mobilevla.sim.scenes import split_of_seed
from mobilevla.tasks.quard_rules import QUARD_TASKS
from mobilevla.tasks.suites import DEFAULT_EPISODES, build_episodes


@pytest.mark.parametrize("suite", ["quard", "g1"])
def test_splits_are_separate_and_generation_deterministic(suite):
    train = build_episodes(suite, "train", 1)
    seen = build_episodes(suite, "val_seen", 1)
    unseen = build_episodes(suite, "val_unseen", 1)
    assert len(train) == len(seen) == len(unseen) == (6 if suite == "quard" else 12)
    assert {split_of_seed(e.spec.scene_seed) for e in train + seen} == {"train"}
    assert {split_of_seed(e.spec.scene_seed) for e in unseen} == {"val_unseen"}
    assert all(a.spec.start != b.spec.start for a, b in zip(train, seen))  # new episodes on seen scenes
    again = build_episodes(suite, "val_unseen", 1)
    assert [e.spec.to_dict() for e in again] == [e.spec.to_dict() for e in unseen]
    assert len({e.episode_id for e in train + seen + unseen}) == 3 * len(train)


def test_quard_tasks_have_their_time_limits_and_instructions():
    eps = build_episodes("quard", "val_unseen", 2)
    assert [e.meta["task"] for e in eps[::2]] == list(QUARD_TASKS)
    limits = {e.meta["task"]: e.max_steps for e in eps}
    assert limits == {"distinguish": 80, "go_to": 80, "go_avoid": 80, "go_through": 60, "crawl": 80, "unload": 60}
    by = {e.meta["task"]: e for e in eps}
    assert by["unload"].spec.held_object == "ball_0" and "tray" in by["unload"].instruction
    assert by["crawl"].spec.scene_options["low_bars"] == 1 and "Crawl" in by["crawl"].instruction
    assert DEFAULT_EPISODES == {"r2r": 20, "rxr": 20, "quard": 25, "g1": 10}


def test_g1_targets_are_graspable_objects_named_in_the_instruction():
    from mobilevla.sim.scenes import generate_scene

    for e in build_episodes("g1", "val_unseen", 1):
        scene = generate_scene(e.spec.scene_seed, e.spec.split, e.spec.scene_options)
        target = scene.object(e.spec.goal_object_id)
        assert target.graspable
        assert f"{target.color} {target.category.replace('_', ' ')}" in e.instruction
        g = e.meta["goal"]
        assert ("place" in g["stages"]) == (g["place_xy"] is not None) == (e.meta["task"] in ("pick_place", "long_horizon"))
