"""The Env on real MuJoCo scenes: shapes, no NaNs, walls, sliding, discrete actions, bad actions,
determinism, crawl, skills (success and failure), several processes."""

import math
import multiprocessing as mp

import numpy as np
import pytest

from mobilevla.sim.config import SimConfig
from mobilevla.sim.env import MobileVLAEnv
from mobilevla.sim.episode import EpisodeSpec, sample_episodes
from mobilevla.types import Pose2D, TaskAction

EMPTY = {"n_rooms": 1, "room_size": [4.0, 4.0], "furniture": False, "obstacles": False}


def _env(**kw):
    return MobileVLAEnv(SimConfig(**kw))


def _ep(robot, x, y, yaw, opts=EMPTY, **kw):
    return EpisodeSpec(episode_id="t", scene_seed=0, robot=robot, start=Pose2D(x, y, yaw), goal_xy=(1.0, 1.0),
                       scene_options=opts, **kw)


@pytest.mark.parametrize("robot", ["go2", "g1"])
def test_reset_and_step_in_several_scenes(robot):
    env = _env(image_size=64, n_points=256)
    try:
        for ep in sample_episodes("train", 3, robot, n_scenes=3, scene_options={"max_rooms": 3}):
            obs, info = env.reset(options={"episode": ep})
            assert obs.rgb.shape == (1, 64, 64, 3) and obs.rgb.dtype == np.uint8
            assert obs.depth.shape == (1, 64, 64) and obs.depth.dtype == np.float32
            assert obs.points.shape == (256, 6) and obs.points.dtype == np.float32
            for k in range(6):
                obs, r, term, trunc, info = env.step(TaskAction(0.5, 0.1, 0.4 * (-1) ** k))
                assert np.isfinite(obs.points).all() and np.isfinite(obs.depth).all() and math.isfinite(r)
                assert np.isfinite(env.body.d.qpos).all()
            d = obs.depth[0]
            assert d.max() <= 10.0 and (d[d > 0] >= 0.2).all()
            for key in ("pose", "position", "geodesic_distance_m", "collided", "stopped", "skill", "held_object", "objects_in_view", "step"):
                assert key in info
            assert info["step"] == 6 and set(info["skill"]) == {"name", "ok", "reason", "done"}
    finally:
        env.close()


def test_points_match_the_geometry():
    env = _env(image_size=64, n_points=512)
    try:
        obs, _ = env.reset(options={"episode": _ep("go2", 1.5, 2.0, 0.0)})
        # facing the east wall: its inner face is at x = 3.95, so 2.45 m ahead of the base
        pts = obs.points[:, :3]
        wall = pts[pts[:, 2] > 0.1]  # above the floor
        assert np.allclose(wall[:, 0], 3.95 - 1.5, atol=0.03)
        floor = pts[(pts[:, 2] < 0.05) & (pts[:, 0] < 2.4)]  # short of the wall
        assert len(floor) > 0 and np.abs(floor[:, 2]).max() < 0.02
        K = obs.intrinsics
        assert abs(K.fx - 0.5 * 64 / math.tan(math.radians(29))) < 1e-6
    finally:
        env.close()


@pytest.mark.parametrize("robot", ["go2", "g1"])
def test_walls_block_and_robot_slides_along_them(robot):
    env = _env(render=False)
    try:
        env.reset(options={"episode": _ep(robot, 2.0, 2.0, 0.0)})
        collided = False
        for _ in range(16):
            _, _, _, _, info = env.step(TaskAction(1.0, 0.0, 0.0))
            collided |= info["collided"]
        front = 0.35 if robot == "go2" else 0.20
        assert collided and info["pose"].x + front < 3.95 + 0.02  # blocked by the wall
        assert info["pose"].x + front > 3.95 - 0.05  # and pushed up to it
        # heading 45 degrees into the wall: the robot slides along it (y keeps increasing)
        env.reset(options={"episode": _ep(robot, 3.0, 0.8, math.radians(45))})
        ys = []
        for _ in range(14):
            _, _, _, _, info = env.step(TaskAction(0.8, 0.0, 0.0))
            ys.append(info["pose"].y)
        assert info["pose"].x < 3.95 and ys[-1] - ys[5] > 0.8
    finally:
        env.close()


def test_discrete_actions_move_exactly():
    env = _env(render=False)
    try:
        env.reset(options={"episode": _ep("go2", 1.5, 2.0, 0.0)})
        env.step_discrete(1)
        env.step_discrete(1)
        p = env.pose
        assert abs(p.x - 2.0) < 0.02 and abs(p.y - 2.0) < 0.01  # two 0.25 m steps, each within 1 cm
        env.step_discrete(2)
        assert abs(env.pose.yaw - math.radians(15)) < 0.01
        env.step_discrete(3)
        env.step_discrete(3)
        assert abs(env.pose.yaw + math.radians(15)) < 0.01
        _, _, term, _, info = env.step_discrete(0)
        assert term and info["stopped"]
        with pytest.raises(ValueError, match="discrete action"):
            env.step_discrete(7)
    finally:
        env.close()


@pytest.mark.parametrize("rule", ["clamp", "reject"])
def test_bad_actions_follow_the_rule(rule):
    env = _env(render=False, action_rule=rule)
    try:
        env.reset(options={"episode": _ep("go2", 2.0, 2.0, 0.0)})
        for bad in [TaskAction(float("nan"), 0.0, 0.0), TaskAction(float("inf"), -float("inf"), 1e9), TaskAction(50.0, 0.0, 0.0)]:
            _, r, _, _, info = env.step(bad)
            assert np.isfinite(env.body.d.qpos).all() and math.isfinite(r)
            applied = TaskAction.from_dict(info["action"])
            assert env.robot.limits.contains(applied) and applied.is_finite()
            if rule == "clamp":
                assert info["action_clamped"] and info["action_rejected"] is None
            else:
                assert info["action_rejected"] and applied.velocity == (0.0, 0.0, 0.0)
        _, _, _, _, info = env.step({"velocity": [50.0, 0.0, 0.0], "behavior": "locomotion"})
        if rule == "clamp":
            assert info["action"]["velocity"][0] == env.robot.limits.vx[1]
        _, _, _, _, info = env.step(TaskAction(0.2, 0.0, 0.0, "fly"))
        assert not info["skill"]["ok"] and "no 'fly' skill" in info["skill"]["reason"]
    finally:
        env.close()


def test_same_seed_same_trajectory_and_frames():
    ep = sample_episodes("val_unseen", 1, "go2", scene_options={"max_rooms": 2})[0]
    runs = []
    for _ in range(2):
        env = _env(image_size=64)
        obs, _ = env.reset(options={"episode": ep})
        frames, poses = [obs.rgb], []
        for k in range(8):
            obs, _, _, _, info = env.step(TaskAction(0.6, 0.0, 0.5 * math.sin(k)))
            frames.append(obs.rgb)
            poses.append(info["pose"].to_list())
        env.close()
        runs.append((np.stack(frames), np.array(poses)))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])


def test_crawl_passes_under_a_low_bar_that_blocks_standing():
    bar = {"object_id": "bar", "category": "bar", "kind": "bar", "color": "orange", "position": [2.0, 2.0, 0.36],
           "size": [4.0, 0.06, 0.06], "collides": True}
    opts = dict(EMPTY, extra_objects=[bar])
    env = _env(render=False)
    try:
        for behavior, passes in (("locomotion", False), ("crawl", True)):
            env.reset(options={"episode": _ep("go2", 2.0, 1.0, math.pi / 2, opts=opts)})
            for _ in range(20):
                _, _, _, _, info = env.step(TaskAction(0.4, 0.0, 0.0, behavior))
            assert (info["pose"].y > 2.5) == passes, (behavior, info["pose"])
        assert info["body_height_m"] < 0.2 and info["skill"]["done"]
        _, _, _, _, info = env.step(TaskAction(0.0, 0.0, 0.0, "stand"))
        _, _, _, _, info = env.step(TaskAction(0.0, 0.0, 0.0, "stand"))
        assert info["skill"]["done"] and abs(info["body_height_m"] - env.robot.stand_z) < 0.01
    finally:
        env.close()


TABLE = {"object_id": "table", "category": "table", "color": "brown", "position": [2.5, 3.0, 0.375], "size": [1.0, 0.6, 0.75],
         "surfaces": [0.75], "kind": "furniture"}
CUP = {"object_id": "cup", "category": "cup", "color": "red", "position": [2.5, 2.85, 0.8], "size": [0.08, 0.08, 0.1],
       "shape": "cylinder", "graspable": True, "collides": False, "kind": "small", "on_surface": "table"}
SKILL_SCENE = {"n_rooms": 1, "room_size": [5.0, 5.0], "furniture": False, "obstacles": False, "extra_objects": [TABLE, CUP]}


def _run_skill(env, name, max_periods=8):
    for _ in range(max_periods):
        _, _, _, _, info = env.step(TaskAction(0.0, 0.0, 0.0, name))
        if info["skill"]["done"]:
            return info
    return info


def test_g1_reach_grasp_lift_transport_place():
    env = _env(render=False)
    try:
        env.reset(options={"episode": _ep("g1", 2.5, 2.35, math.pi / 2, opts=SKILL_SCENE, goal_object_id="cup", task="pick")})
        info = _run_skill(env, "grasp")
        assert not info["skill"]["ok"] and "nothing to grasp" in info["skill"]["reason"]
        info = _run_skill(env, "reach")
        assert info["skill"]["ok"] and info["skill"]["done"]
        assert np.linalg.norm(env.body.hand_pos("r") - env.body.object_pos("cup")) < 0.03 or np.linalg.norm(env.body.hand_pos("l") - env.body.object_pos("cup")) < 0.03
        info = _run_skill(env, "grasp")
        assert info["skill"]["ok"] and info["held_object"] == "cup"
        z0 = env.body.object_pos("cup")[2]
        info = _run_skill(env, "lift")
        assert info["skill"]["ok"] and env.body.object_pos("cup")[2] > z0 + 0.12
        _, _, _, _, info = env.step(TaskAction(0.0, 0.0, 0.0, "transport"))
        assert info["skill"]["ok"] and info["held_object"] == "cup"
        info = _run_skill(env, "place")
        assert info["skill"]["ok"] and info["held_object"] is None
        assert abs(env.body.object_pos("cup")[2] - 0.80) < 0.01  # resting on the table top
        info = _run_skill(env, "place")
        assert not info["skill"]["ok"] and "not holding" in info["skill"]["reason"]
        # too far away: reach fails and says so
        env.reset(options={"episode": _ep("g1", 2.5, 1.0, math.pi / 2, opts=SKILL_SCENE, goal_object_id="cup", task="pick")})
        info = _run_skill(env, "reach")
        assert not info["skill"]["ok"] and "out of reach" in info["skill"]["reason"]
    finally:
        env.close()


def test_g1_transport_with_empty_hands_walks_like_locomotion():
    # the robot runtime sends a transport's velocity whether or not anything is held, so the
    # simulated G1 must move the same way: the same path as locomotion, not standing still
    env = _env(render=False)
    try:
        paths = {}
        for behavior in ("locomotion", "transport"):
            env.reset(options={"episode": _ep("g1", 1.0, 1.0, 0.0)})
            for _ in range(6):
                _, _, _, _, info = env.step(TaskAction(0.4, 0.1, 0.2, behavior))
            assert info["held_object"] is None and info["skill"]["name"] == behavior and info["skill"]["ok"]
            p = info["pose"]
            paths[behavior] = (p.x, p.y, p.yaw)
        assert math.dist(paths["transport"][:2], (1.0, 1.0)) > 0.5
        assert np.allclose(paths["transport"], paths["locomotion"], atol=1e-6)
        assert "holding nothing" in info["skill"]["reason"]
    finally:
        env.close()


def test_go2_skills_unload_and_missing_skills():
    ball = {"object_id": "ball", "category": "ball", "color": "blue", "position": [0.5, 0.5, 0.05], "size": [0.1, 0.1, 0.1],
            "shape": "sphere", "graspable": True, "collides": False, "kind": "small"}
    tray = {"object_id": "tray", "category": "tray", "color": "gray", "position": [2.0, 2.0, 0.02], "size": [0.5, 0.5, 0.04],
            "collides": False}
    opts = dict(EMPTY, extra_objects=[ball, tray])
    env = _env(render=False)
    try:
        env.reset(options={"episode": _ep("go2", 2.0, 2.0, 0.0, opts=opts, held_object="ball")})
        _, _, _, _, info = env.step(TaskAction(0.0, 0.0, 0.0))
        assert info["held_object"] == "ball" and env.body.object_pos("ball")[2] > 0.4  # riding on the back
        _, _, _, _, info = env.step(TaskAction(0.0, 0.0, 0.0, "unload"))
        assert info["skill"]["ok"] and info["held_object"] is None
        p = env.body.object_pos("ball")
        assert abs(p[2] - (0.04 + 0.05)) < 0.01 and math.hypot(p[0] - 2.0, p[1] - 2.0) < 0.10  # on the tray
        _, _, _, _, info = env.step(TaskAction(0.0, 0.0, 0.0, "unload"))
        assert not info["skill"]["ok"] and "not carrying" in info["skill"]["reason"]
        _, _, _, _, info = env.step(TaskAction(0.0, 0.0, 0.0, "grasp"))
        assert not info["skill"]["ok"] and "go2 has no 'grasp' skill" in info["skill"]["reason"]
        info = _run_skill(env, "sit")
        assert info["skill"]["ok"] and abs(info["body_height_m"] - env.robot.sit_z) < 0.01
        _, _, term, _, info = env.step(TaskAction.stop())
        assert term and info["stopped"]
    finally:
        env.close()


def test_broken_episodes_raise_clear_errors():
    env = _env(render=False)
    try:
        with pytest.raises(ValueError, match="inside a wall"):
            env.reset(options={"episode": _ep("go2", 3.99, 2.0, 0.0)})
        with pytest.raises(ValueError, match="no object 'sofa_99'"):
            env.reset(options={"episode": _ep("go2", 2.0, 2.0, 0.0, goal_object_id="sofa_99")})
        with pytest.raises(ValueError, match="robot must be go2 or g1"):
            EpisodeSpec(episode_id="x", scene_seed=0, robot="spot", goal_xy=(0, 0))
        ep = _ep("go2", 2.0, 2.0, 0.0)
        assert EpisodeSpec.from_json(ep.to_json()) == ep
    finally:
        env.close()


def _worker(ep_json: str) -> float:
    env = MobileVLAEnv(SimConfig(image_size=32, n_points=64))
    obs, _ = env.reset(options={"episode": EpisodeSpec.from_json(ep_json)})
    for _ in range(3):
        obs, *_ = env.step(TaskAction(0.5, 0.0, 0.2))
    env.close()
    return float(obs.rgb.astype(np.float64).sum() + obs.points.sum())


def test_envs_in_several_processes():
    ep = _ep("go2", 2.0, 2.0, 0.0).to_json()
    with mp.get_context("spawn").Pool(2) as pool:
        a, b = pool.map(_worker, [ep, ep])
    assert a == b and a > 0


def test_several_envs_in_one_process_render_their_own_scene_after_a_reset():
    """Closing one env's camera (a reset into a new scene) must not free another env's
    framebuffer: lockstep evaluation keeps many envs in one process and reuses them."""
    eps = sample_episodes("train", 4, "go2", n_scenes=4, scene_options={"max_rooms": 2})
    turn = TaskAction(0.3, 0.0, 0.3)

    def play(env, ep, n=2):
        obs, _ = env.reset(options={"episode": ep})
        frames = [obs.rgb.copy()]
        for _ in range(n):
            obs, *_ = env.step(turn)
            frames.append(obs.rgb.copy())
        return frames

    envs = [_env(image_size=32, render=True) for _ in range(2)]
    fresh_env = _env(image_size=32, render=True)
    try:
        for env, ep in zip(envs, eps[:2]):  # first episodes, then a reset into other scenes
            play(env, ep)
        reused = [[], []]
        for k, (env, ep) in enumerate(zip(envs, eps[2:])):
            obs, _ = env.reset(options={"episode": ep})
            reused[k].append(obs.rgb.copy())
        for _ in range(2):  # lockstep: the envs take turns
            for k, env in enumerate(envs):
                obs, *_ = env.step(turn)
                reused[k].append(obs.rgb.copy())
        for k, ep in enumerate(eps[2:]):
            fresh = play(fresh_env, ep)
            for a, b in zip(fresh, reused[k]):
                np.testing.assert_array_equal(a, b)
    finally:
        for env in [*envs, fresh_env]:
            env.close()
