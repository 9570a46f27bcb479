"""R2R-CE / RxR-CE files: coordinate conversion, writing, and the loader of real files."""

from __future__ import annotations

import gzip
import json
import math

import pytest

from mobilevla.tasks.vln import (
    VLNEpisode,
    VLNFileError,
    find_split_files,
    gt_entry,
    load_vlnce_episodes,
    load_vlnce_gt,
    r2r_rotation_to_yaw,
    r2r_to_sim,
    sim_to_r2r,
    write_vlnce_split,
    yaw_to_r2r_rotation,
)

# the example episode of reference.md section 3 (a real R2R-CE episode)
REAL = {
    "episode_id": 1, "trajectory_id": 37, "scene_id": "mp3d/s8pcmisQ38h/s8pcmisQ38h.glb",
    "start_position": [5.58, -1.63, 2.82], "start_rotation": [0, -0.794, 0, 0.608],
    "info": {"geodesic_distance": 10.39},
    "goals": [{"position": [11.63, -3.16, 2.00], "radius": 3.0}],
    "instruction": {"instruction_text": "Walk down the stairs, turn right, ...", "instruction_tokens": [2384, 717]},
    "reference_path": [[5.58, -1.63, 2.82], [11.63, -3.16, 2.00]],
}


def test_conversion_is_a_rotation_with_y_up():
    assert sim_to_r2r([1.0, 2.0, 3.0]) == [1.0, 3.0, -2.0]
    assert r2r_to_sim(sim_to_r2r([1.0, 2.0, 3.0])) == [1.0, 2.0, 3.0]
    assert sim_to_r2r([4.0, 5.0]) == [4.0, 0.0, -5.0]  # on the floor
    # sim yaw pi/2 faces +y (north) = Habitat's -z, which is the identity rotation
    assert yaw_to_r2r_rotation(math.pi / 2) == pytest.approx([0, 0, 0, 1])
    for yaw in (-3.0, -1.0, 0.0, 0.5, 2.0, 3.1):
        assert r2r_rotation_to_yaw(yaw_to_r2r_rotation(yaw)) == pytest.approx(yaw)


def test_loads_the_real_r2r_ce_episode(tmp_path):
    p = tmp_path / "val_unseen" / "val_unseen.json.gz"
    p.parent.mkdir()
    p.write_bytes(gzip.compress(json.dumps({"episodes": [REAL], "instruction_vocab": {}}).encode()))
    (ep,) = load_vlnce_episodes(p)
    assert ep.episode_id == "1" and ep.scene_id.startswith("mp3d/")
    assert ep.start_xyz == pytest.approx((5.58, -2.82, -1.63))  # y up -> z up
    assert ep.goal_xyz == pytest.approx((11.63, -2.00, -3.16))
    assert ep.geodesic_distance == 10.39 and ep.goal_radius == 3.0
    # writing it back gives the same positions and rotation (up to normalisation)
    back = ep.to_r2r()
    assert back["start_position"] == pytest.approx(REAL["start_position"])
    q = back["start_rotation"]
    n = math.hypot(-0.794, 0.608)
    assert [q[1], q[3]] == pytest.approx([-0.794 / n, 0.608 / n], abs=1e-4)
    assert find_split_files(tmp_path, "r2r", "val_unseen") == (p, None)


def test_loader_errors_name_file_episode_and_field(tmp_path):
    bad = dict(REAL)
    bad["start_position"] = [1.0, 2.0]
    p = tmp_path / "x.json.gz"
    p.write_bytes(gzip.compress(json.dumps({"episodes": [REAL, bad]}).encode()))
    with pytest.raises(VLNFileError, match=r"x\.json\.gz: episodes\[1\] \(episode_id 1\): start_position"):
        load_vlnce_episodes(p)
    p.write_text(json.dumps({"episodes": [{k: v for k, v in REAL.items() if k != "goals"}]}))
    with pytest.raises(VLNFileError, match="goals: missing"):
        load_vlnce_episodes(p)
    p.write_text('{"episodes": [')
    with pytest.raises(ValueError, match="not valid JSON"):
        load_vlnce_episodes(p)


def test_rxr_language_filter_and_guide_names(tmp_path):
    en = dict(REAL, instruction={"instruction_text": "go", "language": "en-IN", "instruction_id": 5})
    hi = dict(REAL, episode_id=2, instruction={"instruction_text": "jao", "language": "hi-IN"})
    d = tmp_path / "val_unseen"
    d.mkdir()
    (d / "val_unseen_guide.json.gz").write_bytes(gzip.compress(json.dumps({"episodes": [en, hi]}).encode()))
    (d / "val_unseen_guide_gt.json.gz").write_bytes(gzip.compress(json.dumps({"1": {"locations": [[0, 0, 0]]}}).encode()))
    ep_file, gt_file = find_split_files(tmp_path, "rxr", "val_unseen")
    assert gt_file is not None and load_vlnce_gt(gt_file)["1"]["locations"] == [[0, 0, 0]]
    eps = load_vlnce_episodes(ep_file, language="en")
    assert [e.episode_id for e in eps] == ["1"] and eps[0].instruction_extra["instruction_id"] == 5


def test_write_then_read_round_trip(tmp_path):
    ep = VLNEpisode(
        episode_id="7", scene_id="mobilevla/val_unseen/900003", start_xyz=(1.0, 2.0, 0.0), start_yaw=0.3,
        goal_xyz=(4.0, 6.0, 0.0), instruction="Walk forward. Stop next to the red sofa.",
        reference_path=[(1.0, 2.0, 0.0), (4.0, 2.0, 0.0), (4.0, 6.0, 0.0)], geodesic_distance=7.0,
        info={"style": "r2r"},
    )
    gt = {"7": gt_entry([(1.0, 2.0, 0.3), (1.25, 2.0, 0.0)], [1, 0])}
    a, b = write_vlnce_split(tmp_path, "r2r", "val_unseen", [ep], gt)
    assert a.name == "val_unseen.json.gz" and b.name == "val_unseen_gt.json.gz"
    raw = json.loads(gzip.decompress(a.read_bytes()))
    assert raw["episodes"][0]["episode_id"] == 7
    assert raw["episodes"][0]["start_position"] == [1.0, 0.0, -2.0]
    assert raw["instruction_vocab"]["PAD_INDEX"] == 0 and raw["episodes"][0]["instruction"]["instruction_tokens"]
    (back,) = load_vlnce_episodes(a)
    assert back.scene_seed == 900003 and back.start_yaw == pytest.approx(0.3)
    assert back.reference_path[-1] == pytest.approx((4.0, 6.0, 0.0)) and back.info["style"] == "r2r"
    assert load_vlnce_gt(b)["7"] == {"actions": [1, 0], "forward_steps": 1, "locations": [[1.0, 0.0, -2.0], [1.25, 0.0, -2.0]]}


def test_generated_files_run_from_data_and_real_scenes_need_habitat(tmp_path):
    from mobilevla.cli import main
    from mobilevla.eval.runner import RunConfig, run_suite
    from mobilevla.tasks.habitat_backend import HabitatVLNEnv, habitat_available, to_discrete
    from mobilevla.tasks.suites import build_episodes
    from mobilevla.types import TaskAction

    assert main(["eval", "generate", "--suite", "r2r", "--split", "val_seen", "--episodes", "2", "--out", str(tmp_path / "d")]) == 0
    from_files = build_episodes("r2r", "val_seen", 2, data=str(tmp_path / "d"))
    generated = build_episodes("r2r", "val_seen", 2)
    for a, b in zip(from_files, generated):
        assert (a.episode_id, a.spec.scene_seed, a.spec.instruction, a.spec.scene_options) == (
            b.episode_id, b.spec.scene_seed, b.spec.instruction, b.spec.scene_options)
        assert a.spec.start.to_list() == pytest.approx(b.spec.start.to_list())
        assert a.spec.goal_xy == pytest.approx(b.spec.goal_xy) and a.reference == b.reference
    # a real Matterport3D episode cannot run in the MuJoCo scenes: the error says what is needed
    p = tmp_path / "real.json.gz"
    p.write_bytes(gzip.compress(json.dumps({"episodes": [REAL]}).encode()))
    with pytest.raises(ValueError, match="habitat-sim"):
        run_suite(RunConfig(policy="forward", suite="r2r", split="val_unseen", episodes=1, out=str(tmp_path / "o"), data=str(p)))
    if not habitat_available():
        with pytest.raises(RuntimeError, match="habitat-sim"):
            HabitatVLNEnv("/nonexistent")
    assert [to_discrete(a) for a in (TaskAction.stop(), TaskAction(1.0, 0, 0), TaskAction(0, 0, 1.05), TaskAction(0, 0, -1.05))] == [0, 1, 2, 3]
