"""Generated R2R-CE / RxR-CE suites on the simulator's scenes: deterministic, true, in VLN-CE format."""

from __future__ import annotations

import math

import pytest

from mobilevla.cli import main
from mobilevla.sim.scenes import split_of_seed
from mobilevla.tasks.instructions import check_instruction, scene_map
from mobilevla.tasks.vln import find_split_files, load_vlnce_episodes, load_vlnce_gt, r2r_to_sim
from mobilevla.tasks.vln_suite import VLNSuiteOptions, generate_vln_suite, scene_and_grid


@pytest.fixture(scope="module")
def suites():
    return {s: generate_vln_suite(s, "val_unseen", 6) for s in ("r2r", "rxr")}


@pytest.mark.parametrize("suite", ["r2r", "rxr"])
def test_instructions_are_true_of_their_scenes(suites, suite):
    eps, _ = suites[suite]
    opt = VLNSuiteOptions()
    for e in eps:
        scene, _ = scene_and_grid(e.scene_seed, "val_unseen", opt.min_rooms, opt.max_rooms, "go2")
        smap = scene_map(scene)
        path = [p[:2] for p in e.reference_path]
        assert check_instruction(e.instruction, smap, path, e.start_yaw) == [], e.instruction
        ids = {o.object_id for o in scene.objects}
        assert set(e.info["landmarks"]) <= ids


def test_instruction_styles_differ_in_length(suites):
    mean = {s: sum(len(e.instruction.split()) for e in suites[s][0]) / len(suites[s][0]) for s in suites}
    assert 15 <= mean["r2r"] <= 50
    assert mean["rxr"] >= 80


def test_episodes_are_reachable_and_gt_traces_the_path(suites):
    eps, gt = suites["r2r"]
    for e in eps:
        assert 4.0 <= e.geodesic_distance <= 14.0
        locs = gt[e.episode_id]["locations"]
        assert gt[e.episode_id]["actions"][-1] == 0
        start, end = r2r_to_sim(locs[0]), r2r_to_sim(locs[-1])
        assert math.dist(start[:2], e.start_xyz[:2]) < 1e-6
        assert math.dist(end[:2], e.goal_xyz[:2]) < 0.3


def test_generation_is_deterministic_and_val_unseen_scenes_are_unseen(suites):
    again, _ = generate_vln_suite("r2r", "val_unseen", 6)
    assert [e.to_r2r() for e in again] == [e.to_r2r() for e in suites["r2r"][0]]
    assert {split_of_seed(e.scene_seed) for e in again} == {"val_unseen"}
    train, _ = generate_vln_suite("r2r", "train", 2)
    seen, _ = generate_vln_suite("r2r", "val_seen", 2)
    assert {split_of_seed(e.scene_seed) for e in train + seen} == {"train"}
    assert train[0].scene_seed == seen[0].scene_seed and train[0].start_xyz != seen[0].start_xyz


def test_generate_cli_writes_loadable_files(tmp_path, capsys):
    assert main(["eval", "generate", "--suite", "rxr", "--split", "val_unseen", "--episodes", "2", "--out", str(tmp_path)]) == 0
    ep_file, gt_file = find_split_files(tmp_path, "rxr", "val_unseen")
    assert ep_file.name == "val_unseen_guide.json.gz" and gt_file.name == "val_unseen_guide_gt.json.gz"
    eps = load_vlnce_episodes(ep_file, language="en")
    assert len(eps) == 2 and set(load_vlnce_gt(gt_file)) == {"1", "2"}


def test_episode_identity_does_not_depend_on_count_or_offset():
    few, _ = generate_vln_suite("r2r", "test", 3)
    many, _ = generate_vln_suite("r2r", "test", 9)
    later, _ = generate_vln_suite("r2r", "test", 4, offset=5)
    assert few == many[:3]
    assert later == many[5:9]
    assert [e.episode_id for e in later] == ["6", "7", "8", "9"]
    assert many[0].scene_id == many[1].scene_id != many[2].scene_id  # two consecutive episodes per scene
