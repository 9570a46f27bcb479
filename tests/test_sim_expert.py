"""The expert: reaches its goal in >= 99% of generated episodes; trajectories on disk; the CLI."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from mobilevla.sim.config import SimConfig
from mobilevla.sim.env import MobileVLAEnv
from mobilevla.sim.episode import EpisodeSpec, sample_episodes
from mobilevla.sim.expert import ExpertPolicy, record_expert_trajectory, run_expert
from mobilevla.trajectory import Trajectory
from mobilevla.types import NavCommand, Pose2D


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["go2", "g1"])
def test_expert_reaches_goal_in_99_percent_of_episodes(robot):
    eps = sample_episodes("train", 100, robot, n_scenes=25, scene_options={"max_rooms": 3})
    env = MobileVLAEnv(SimConfig(render=False))
    ok = 0
    for ep in eps:
        r = run_expert(env, ep)
        ok += bool(r["success"] and r["geodesic_distance_m"] < 0.5)
    env.close()
    assert ok >= 99, f"{robot}: expert reached {ok}/100 goals"


def test_expert_discrete_actions_reach_goal():
    ep = sample_episodes("val_seen", 1, "go2", scene_options={"max_rooms": 2})[0]
    env = MobileVLAEnv(SimConfig(render=False))
    env.reset(options={"episode": ep})
    ex = ExpertPolicy(env)
    ex.reset()
    for _ in range(400):
        a = ex.act_discrete()
        _, _, term, _, info = env.step_discrete(a)
        if term:
            break
    env.close()
    assert info["stopped"] and info["geodesic_distance_m"] < 0.5


def test_g1_expert_pick_and_place():
    table = {"object_id": "table", "category": "table", "color": "brown", "position": [2.5, 3.6, 0.375], "size": [1.0, 0.6, 0.75], "surfaces": [0.75]}
    shelf = {"object_id": "cabinet", "category": "cabinet", "color": "white", "position": [0.6, 1.0, 0.45], "size": [0.6, 0.45, 0.9], "surfaces": [0.9]}
    cup = {"object_id": "cup", "category": "cup", "color": "red", "position": [2.5, 3.45, 0.8], "size": [0.08, 0.08, 0.1],
           "shape": "cylinder", "graspable": True, "collides": False, "kind": "small", "on_surface": "table"}
    opts = {"n_rooms": 1, "room_size": [5.0, 5.0], "furniture": False, "obstacles": False, "extra_objects": [table, shelf, cup]}
    ep = EpisodeSpec(episode_id="pp", scene_seed=0, robot="g1", start=Pose2D(3.5, 1.5, 0.0), goal_object_id="cup", task="pick_place",
                     params={"target_object_id": "cabinet"}, scene_options=opts, max_steps=200)
    env = MobileVLAEnv(SimConfig(render=False))
    r = run_expert(env, ep)
    env.close()
    names = [l.skill["name"] for l in r["labels"] if l.skill]
    assert r["success"], names
    for s in ("reach", "grasp", "lift", "transport", "place"):
        assert s in names


def test_record_expert_trajectory_writes_the_folder_format(tmp_path):
    ep = sample_episodes("train", 1, "go2", scene_options={"max_rooms": 2}, max_geodesic_m=5.0)[0]
    env = MobileVLAEnv(SimConfig(image_size=64, n_points=128))
    traj = record_expert_trajectory(env, ep, tmp_path / "ep")
    env.close()
    back = Trajectory.load(tmp_path / "ep")
    assert back.success and back.episode_id == ep.episode_id and len(back.steps) == len(traj.steps) > 3
    from PIL import Image

    for st in back.steps:
        assert np.asarray(Image.open(tmp_path / "ep" / f"rgb/{st.step_index:04d}.png")).shape == (64, 64, 3)
        assert np.load(tmp_path / "ep" / f"depth/{st.step_index:04d}.npy").dtype == np.float32
        assert np.load(tmp_path / "ep" / f"points/{st.step_index:04d}.npy").shape == (128, 6)
        NavCommand.parse(st.nav_action)
        assert 0.0 <= st.progress <= 1.0
    assert back.steps[-1].action.behavior == "stop" and back.steps[-1].distance_to_goal_m < 0.35
    assert any(st.objects_in_view for st in back.steps)
    assert json.loads((tmp_path / "ep" / "semantic_map.json").read_text())["scene_id"] == back.scene_id


def test_cli_render_writes_pictures(tmp_path):
    out = tmp_path / "render"
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "sim", "render", "--robot", "g1", "--scene-seed", "2", "--size", "64",
                        "--steps", "30", "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    for f in ("topdown.png", "ego_rgb.png", "ego_depth.png", "ego.gif", "semantic_map.json", "chase.png"):
        assert (out / f).stat().st_size > 0


def test_vln_expert_faces_the_goal_landmark_before_it_stops():
    """"Stop next to the X": the expert's last decision is taken facing X, so that the stop is
    visible in its last frame."""
    import math

    from mobilevla.tasks.suites import vln_to_spec
    from mobilevla.tasks.vln_suite import VLNSuiteOptions, generate_vln_suite

    eps, _ = generate_vln_suite("r2r", "train", 4, VLNSuiteOptions(episodes_per_scene=2, min_rooms=2, max_rooms=2, min_geodesic_m=3.0, max_geodesic_m=6.0))
    specs = [vln_to_spec(e, "train") for e in eps if e.info.get("goal_landmark")]
    assert specs, "no episode names a goal landmark"
    env = MobileVLAEnv(SimConfig(render=False))
    try:
        for spec in specs[:2]:
            assert spec.params["goal_landmark"]
            r = run_expert(env, spec)
            assert r["success"] and r["stopped"]
            o = env.scene.object(spec.params["goal_landmark"])
            p = env.pose
            bearing = math.atan2(o.position[1] - p.y, o.position[0] - p.x) - p.yaw
            bearing = math.atan2(math.sin(bearing), math.cos(bearing))
            assert abs(math.degrees(bearing)) < 5.0, (spec.episode_id, math.degrees(bearing))
    finally:
        env.close()


def test_perturbed_rollout_recovers_and_marks_the_injected_steps(tmp_path):
    """DART noise: some navigation steps run a random command (marked ``perturbed``), the
    expert still reaches the goal, the same seed injects the same noise, and the flag survives
    the trajectory folder round trip."""
    from mobilevla.sim.expert import Perturbation

    ep = sample_episodes("train", 1, "go2", scene_options={"max_rooms": 2}, seed=3)[0]
    env = MobileVLAEnv(SimConfig(render=False))
    clean = run_expert(env, ep)
    noisy = run_expert(env, ep, perturb=Perturbation(rate=0.3, seed=1))
    again = run_expert(env, ep, perturb=Perturbation(rate=0.3, seed=1))
    env.close()
    assert not any(l.perturbed for l in clean["labels"])
    flags = [l.perturbed for l in noisy["labels"]]
    assert sum(flags) >= 3 and noisy["success"] and noisy["geodesic_distance_m"] < 0.5
    assert flags == [l.perturbed for l in again["labels"]]
    assert not flags[0] and not flags[-1] and noisy["labels"][-1].action.behavior == "stop"
    # the perturbed steps' labels describe the injected command, which differs from the expert's path
    assert noisy["positions"] != clean["positions"]
    assert all(l.action.behavior == "locomotion" and abs(l.action.omega) > 0.5 for l in noisy["labels"] if l.perturbed)
    with pytest.raises(ValueError, match="rate"):
        Perturbation(rate=1.5)

    env = MobileVLAEnv(SimConfig(render=False, image_size=32))
    traj = record_expert_trajectory(env, ep, tmp_path / "ep", perturb=Perturbation(rate=0.3, seed=1))
    env.close()
    back = Trajectory.load(tmp_path / "ep")
    assert [s.perturbed for s in back.steps] == [s.perturbed for s in traj.steps] and any(s.perturbed for s in back.steps)
    assert back.extras["perturbation"]["rate"] == 0.3


def test_visible_goal_stop_and_the_final_turn_speed():
    """``visible_stop_m``: a VLN expert stops as soon as its goal landmark is in view, close and
    ahead (never a look-alike far from the goal); without it every episode ends at the goal.
    With ``face_turn_frac=0.8`` the turn toward the landmark before the stop is no faster than
    the path follower's turns, so the history before a stop does not give it away."""
    from mobilevla.experiments.episodes import tiny_vln_episodes
    from mobilevla.experiments.presets import PRESETS

    eps = [e.spec for e in tiny_vln_episodes("r2r", "train", 16, PRESETS["quick"])]
    env = MobileVLAEnv(SimConfig(render=False))
    early = 0
    for ep in eps:
        plain = run_expert(env, ep, face_turn_frac=0.8)
        turn_limit = 0.8 * env.robot.limits.omega[1] + 1e-6
        assert plain["success"] and plain["geodesic_distance_m"] < 0.5
        assert all(abs(l.action.omega) <= turn_limit for l in plain["labels"])
        r = run_expert(env, ep, visible_stop_m=2.0)
        assert r["success"] and r["labels"][-1].action.behavior == "stop"
        if r["geodesic_distance_m"] > 0.6:
            early += 1
            seen = [o for o in r["labels"][-1].objects_in_view if o.object_id == ep.params["goal_landmark"]]
            assert seen and seen[0].distance_m <= 2.0 and abs(math.degrees(seen[0].bearing_rad)) <= 20.0
            assert r["geodesic_distance_m"] <= 3.0 and len(r["labels"]) < len(plain["labels"])
    env.close()
    assert early >= 2, f"only {early} of {len(eps)} episodes stopped on sight"


def test_stop_views_are_stops_seen_from_other_poses(tmp_path):
    """``StopViews``: after a successful VLN stop, views from other poses where the stop rule
    holds (goal landmark in view, close, ahead; the goal inside the success radius), saved with
    stop labels and files; the data engine turns them into step samples with the final history."""
    import glob

    from PIL import Image

    from mobilevla.data.config import DataConfig
    from mobilevla.data.engine import generate, load_sources
    from mobilevla.experiments.episodes import tiny_vln_episodes
    from mobilevla.experiments.presets import PRESETS
    from mobilevla.sim.expert import StopViews, stop_view_frames

    eps = [e.spec for e in tiny_vln_episodes("r2r", "train", 2, PRESETS["quick"])]
    env = MobileVLAEnv(SimConfig(render=True, image_size=32))
    sv = StopViews(n=3, max_m=2.0)
    for ep in eps:
        traj = record_expert_trajectory(env, ep, tmp_path / "t" / ep.episode_id, suite="r2r", stop_views=sv)
        assert traj.success and traj.steps[-1].action.behavior == "stop"
        views = Trajectory.load(tmp_path / "t" / ep.episode_id).extras["stop_views"]
        assert len(views) == 3
        lm = ep.params["goal_landmark"]
        poses = set()
        for k, v in enumerate(views):
            assert v["action"]["behavior"] == "stop" and v["step_index"] == traj.steps[-1].step_index
            seen = [o for o in v["objects_in_view"] if o["object_id"] == lm]
            assert seen and seen[0]["distance_m"] <= 2.0 and abs(math.degrees(seen[0]["bearing_rad"])) <= 20.0
            assert v["distance_to_goal_m"] <= ep.goal_radius_m - sv.margin_m
            poses.add((round(v["pose"]["x"], 2), round(v["pose"]["y"], 2)))
            for path in stop_view_frames(k).values():
                assert (tmp_path / "t" / ep.episode_id / path).is_file()
            assert np.asarray(Image.open(tmp_path / "t" / ep.episode_id / stop_view_frames(k)["rgb"])).shape == (32, 32, 3)
        assert len(poses) == 3  # three different places
    # the same seed gives the same views
    again = record_expert_trajectory(env, eps[0], tmp_path / "again", suite="r2r", stop_views=sv)
    assert again.extras["stop_views"] == Trajectory.load(tmp_path / "t" / eps[0].episode_id).extras["stop_views"]
    env.close()
    with pytest.raises(ValueError, match="min_m"):
        StopViews(min_m=3.0, max_m=2.0)

    res = generate(load_sources(sorted(glob.glob(str(tmp_path / "t" / "*")))), tmp_path / "data",
                   DataConfig(mix={"episode": 1.0, "step": 1000.0, "nav": 0.0}), progress=False)
    recs = [json.loads(line) for line in open(res.dataset)]
    views = [r for r in recs if "-stopview-" in r["id"]]
    assert len(views) == 6
    finals = {r["episode_id"]: r for r in recs if r["granularity"] == "step" and r["action"]["behavior"] == "stop" and "-stopview-" not in r["id"]}
    for r in views:
        assert r["action"]["behavior"] == "stop" and "stop" in r["output"].split("</think>")[0].lower()
        assert r["history"] == finals[r["episode_id"]]["history"]  # the final decision's history
        cur = r["observation"]["rgb"]["paths"][-1]
        assert "/stop_views/rgb/" in cur and (res.dataset.parent / cur).is_file()
        assert r["observation"]["rgb"]["paths"][:-1] == finals[r["episode_id"]]["observation"]["rgb"]["paths"][:-1]


def test_decoy_views_are_other_objects_ahead_labelled_with_the_experts_move(tmp_path):
    """``DecoyViews``: after a successful VLN stop, views of non-goal objects near the path,
    close and ahead as a stop view shows the goal, each labelled with the move a fresh expert
    makes there and anchored to the nearest trajectory step; the data engine turns them into
    step samples with that step's history and earlier frames."""
    import glob

    from mobilevla.data.config import DataConfig
    from mobilevla.data.engine import generate, load_sources
    from mobilevla.experiments.episodes import tiny_vln_episodes
    from mobilevla.experiments.presets import PRESETS
    from mobilevla.sim.expert import DecoyViews, decoy_view_frames

    eps = [e.spec for e in tiny_vln_episodes("r2r", "train", 2, PRESETS["quick"])]
    env = MobileVLAEnv(SimConfig(render=True, image_size=32))
    dv = DecoyViews(n=3, max_m=2.0)
    total = 0
    for ep in eps:
        d = tmp_path / "t" / ep.episode_id
        traj = record_expert_trajectory(env, ep, d, suite="r2r", visible_stop_m=2.0, decoy_views=dv)
        assert traj.success
        views = Trajectory.load(d).extras["decoy_views"]
        assert 1 <= len(views) <= 3  # fewer where few poses qualify
        total += len(views)
        lm = ep.params["goal_landmark"]
        positions = traj.extras["positions"]
        by_index = {s.step_index: k for k, s in enumerate(traj.steps)}
        for k, v in enumerate(views):
            assert v["action"]["behavior"] != "stop" and v["nav_action"] != "stop"
            assert v["distance_to_goal_m"] > ep.goal_radius_m + dv.margin_m
            close = [o for o in v["objects_in_view"] if o["distance_m"] <= 2.0 and abs(math.degrees(o["bearing_rad"])) <= 20.0]
            assert close and all(o["object_id"] != lm for o in close)
            assert not any(o["object_id"] == lm and o["distance_m"] <= 2.0 for o in v["objects_in_view"])
            # anchored to the nearest unperturbed step
            xy = np.array([v["pose"]["x"], v["pose"]["y"]])
            dists = {s.step_index: float(np.hypot(*(np.array(positions[j][:2]) - xy)))
                     for j, s in enumerate(traj.steps) if not s.perturbed and s.action.behavior != "stop"}
            assert v["step_index"] in by_index and dists[v["step_index"]] == pytest.approx(min(dists.values()))
            for path in decoy_view_frames(k).values():
                assert (d / path).is_file()
    again = record_expert_trajectory(env, eps[0], tmp_path / "again", suite="r2r", visible_stop_m=2.0, decoy_views=dv)
    assert again.extras["decoy_views"] == Trajectory.load(tmp_path / "t" / eps[0].episode_id).extras["decoy_views"]
    env.close()
    with pytest.raises(ValueError, match="min_m"):
        DecoyViews(min_m=3.0, max_m=2.0)

    res = generate(load_sources(sorted(glob.glob(str(tmp_path / "t" / "*")))), tmp_path / "data",
                   DataConfig(mix={"episode": 1.0, "step": 1000.0, "nav": 0.0}), progress=False)
    recs = [json.loads(line) for line in open(res.dataset)]
    views = [r for r in recs if "-decoyview-" in r["id"]]
    assert len(views) == total
    steps = {(r["episode_id"], r["step_index"]): r for r in recs if r["granularity"] == "step" and "view-" not in r["id"]}
    for r in views:
        assert r["action"]["behavior"] != "stop" and "stop" not in r["output"].split("<answer>")[-1].lower()
        anchor = steps[(r["episode_id"], r["step_index"])]
        assert r["history"] == anchor["history"]
        cur = r["observation"]["rgb"]["paths"][-1]
        assert "/decoy_views/rgb/" in cur and (res.dataset.parent / cur).is_file()
        assert r["observation"]["rgb"]["paths"][:-1] == anchor["observation"]["rgb"]["paths"][:-1]
