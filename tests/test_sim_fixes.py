"""Regression tests for the problems integrators reported (arm ranges, coasting arm skills,
finite geodesics, turning next to walls, object positions, non-finite flag, deploy helpers,
executed-motion labels, QUARD expert, chase camera)."""

import math

import numpy as np
import pytest

from mobilevla.sim.config import SimConfig
from mobilevla.sim.env import MobileVLAEnv
from mobilevla.sim.episode import EpisodeSpec
from mobilevla.sim.expert import executed_nav_command, run_expert
from mobilevla.sim.navgrid import NavGrid
from mobilevla.sim.robots import G1, GO2
from mobilevla.types import NavCommand, Pose2D, TaskAction

EMPTY = {"n_rooms": 1, "room_size": [5.0, 5.0], "furniture": False, "obstacles": False}
TABLE = {"object_id": "table", "category": "table", "color": "brown", "position": [2.5, 3.6, 0.375], "size": [1.0, 0.6, 0.75], "surfaces": [0.75]}
CUP = {"object_id": "cup", "category": "cup", "color": "red", "position": [2.5, 3.45, 0.8], "size": [0.08, 0.08, 0.1],
       "shape": "cylinder", "graspable": True, "collides": False, "kind": "small", "on_surface": "table"}


def _g1_env(start=Pose2D(2.5, 2.6, math.pi / 2), render=False):
    ep = EpisodeSpec(episode_id="g1fix", scene_seed=0, robot="g1", start=start, goal_object_id="cup", task="pick",
                     scene_options=dict(EMPTY, extra_objects=[TABLE, CUP]), max_steps=100)
    env = MobileVLAEnv(SimConfig(render=render, image_size=64, n_points=128))
    obs, info = env.reset(options={"episode": ep})
    return env, obs, info


def test_arm_ranges_compile_in_radians_and_suite_workaround_is_a_noop():
    env, _, _ = _g1_env()
    try:
        m = env.world.model
        for side in ("r", "l"):
            for jn, rng in (("yaw", G1.arm.yaw_range), ("pitch", G1.arm.pitch_range), ("elbow", G1.arm.elbow_range)):
                assert np.allclose(m.jnt_range[m.joint(f"{side}_{jn}").id], rng)
        before = m.jnt_range.copy()
        from mobilevla.tasks.suites import after_reset

        after_reset(env)
        assert np.array_equal(before, m.jnt_range)
    finally:
        env.close()


def test_reach_right_after_driving_reaches_and_names_the_object():
    env, _, info = _g1_env(Pose2D(2.5, 2.7, math.pi / 2))
    try:
        for _ in range(2):  # drive at speed toward the table, then reach at once (the base is coasting)
            _, _, _, _, info = env.step(TaskAction(0.6, 0.0, 0.0))
        assert np.hypot(*env.body.d.qvel[list(env.world.idx.dof_base[:2])]) > 0.3
        for _ in range(8):
            _, _, _, _, info = env.step(TaskAction(0.0, 0.0, 0.0, "reach"))
            if info["skill"]["done"]:
                break
        assert info["skill"]["ok"] and info["skill"]["done"], info["skill"]
        assert info["skill"]["object"] == "cup"
        _, _, _, _, info = env.step(TaskAction(0.0, 0.0, 0.0, "grasp"))
        assert info["held_object"] == "cup"
        assert np.allclose(info["held_object_pos"], env.object_position("cup"), atol=1e-3)
        assert set(info["objects"]) == {"cup"} and np.allclose(info["objects"]["cup"], env.object_position("cup"), atol=1e-3)
        assert np.allclose(env.object_position("table"), TABLE["position"])
        with pytest.raises(ValueError):
            env.object_position("nope")
    finally:
        env.close()


def test_geodesic_is_finite_from_a_disconnected_pocket():
    # a wall splits the world; the goal is only on the right side
    g = NavGrid((0, 0, 4, 2), [(1.9, 0, 2.1, 2)], 0.1, 0.05)
    a, b = (1.0, 1.0), (3.0, 1.0)
    assert math.isinf(g.geodesic_distance(a, b))
    d = g.geodesic_distance(a, b, connected=True)
    assert math.isfinite(d) and d >= math.dist(a, b) - 1e-6
    assert g.geodesic_distance(b, b, connected=True) < 0.1


def test_env_geodesic_stays_finite():
    ep = EpisodeSpec(episode_id="pocket", scene_seed=0, robot="go2", start=Pose2D(1.0, 1.0, 0.0), goal_xy=(4.0, 4.0),
                     scene_options=EMPTY, max_steps=50)
    env = MobileVLAEnv(SimConfig(render=False))
    try:
        env.reset(options={"episode": ep})
        for _ in range(10):  # press into the wall corner (the inflated margin)
            _, _, _, _, info = env.step(TaskAction(-1.0, 0.6, 0.0))
            assert math.isfinite(info["geodesic_distance_m"]) and info["geodesic_distance_m"] > 3.0
    finally:
        env.close()


def test_go2_turns_in_place_on_any_free_cell_next_to_a_wall():
    assert GO2.nav_radius >= GO2.collision_half_length + GO2.collision_radius - 1e-9
    env = MobileVLAEnv(SimConfig(render=False))
    ep = EpisodeSpec(episode_id="wall", scene_seed=0, robot="go2", start=Pose2D(2.5, 2.5, 0.0), goal_xy=(2.5, 2.5),
                     scene_options=EMPTY, max_steps=50)
    try:
        env.reset(options={"episode": ep})
        g = env.navgrid
        # the free cell closest to the south wall, facing along the wall
        y = min(g.center((i, 0))[1] for i in range(g.shape[0]) if g.free[i, g.cell((2.5, 2.5))[1]])
        ep2 = EpisodeSpec(episode_id="wall2", scene_seed=0, robot="go2", start=Pose2D(2.5, y, 0.0), goal_xy=(2.5, 2.5),
                          scene_options=EMPTY, max_steps=50)
        env.reset(options={"episode": ep2})
        for _ in range(8):
            _, _, _, _, info = env.step(TaskAction(0.0, 0.0, 1.5))
        assert abs(math.remainder(env.pose.yaw - 8 * 0.25 * 1.5, 2 * math.pi)) < 0.35
        assert abs(env.pose.y - y) < 0.03
    finally:
        env.close()


def test_action_nonfinite_flag_and_deploy_helpers():
    ep = EpisodeSpec(episode_id="h", scene_seed=0, robot="go2", start=Pose2D(2.5, 2.5, 0.0), goal_xy=(4.0, 4.0),
                     scene_options=EMPTY, max_steps=50)
    env = MobileVLAEnv(SimConfig(image_size=32, n_points=64))
    try:
        obs, info = env.reset(options={"episode": ep})
        assert info["action_nonfinite"] is False
        obs, _, _, _, info = env.step(TaskAction(float("nan"), 0.0, 0.0))
        assert info["action_nonfinite"] and info["action_clamped"] and obs is not None
        obs, _, _, _, info = env.step(TaskAction(1.0, 0.0, 0.0), render=False)
        assert obs is None and not info["action_nonfinite"]
        env.halt()
        assert np.allclose(env.body.d.qvel[list(env.world.idx.dof_base[:3])], 0.0)
        p = env.pose
        env.step(TaskAction(0.0, 0.0, 0.0), render=False)
        assert math.dist((p.x, p.y), (env.pose.x, env.pose.y)) < 1e-3
        o = env.observe()
        assert o.rgb.shape == (1, 32, 32, 3) and o.points.shape == (64, 6)
    finally:
        env.close()


def test_executed_nav_command_rounds_the_motion():
    p = Pose2D(0.0, 0.0, 0.0)
    assert executed_nav_command(p, Pose2D(0.062, 0.0, 0.0)) == NavCommand("forward", 5.0)
    assert executed_nav_command(p, Pose2D(0.0, 0.0, math.radians(22))) == NavCommand("left", 20.0)
    assert executed_nav_command(p, Pose2D(0.0, 0.0, -math.radians(6))) == NavCommand("right", 5.0)
    assert executed_nav_command(p, Pose2D(0.2, 0.0, math.radians(5))) == NavCommand("forward", 20.0)
    assert executed_nav_command(p, Pose2D(0.001, 0.0, 0.0)).text() == "stop"
    assert executed_nav_command(p, Pose2D(0.2, 0.0, 0.0), "stop").text() == "stop"


def test_expert_labels_are_the_executed_motion():
    ep = EpisodeSpec(episode_id="lab", scene_seed=0, robot="go2", start=Pose2D(1.0, 1.0, 0.0), goal_xy=(4.0, 4.0),
                     scene_options=EMPTY, max_steps=80)
    env = MobileVLAEnv(SimConfig(render=False))
    try:
        r = run_expert(env, ep)
        assert r["success"]
        pos = r["positions"]
        for k, lab in enumerate(r["labels"]):
            c = NavCommand.parse(lab.nav_action)
            before = lab.pose
            after = r["labels"][k + 1].pose if k + 1 < len(r["labels"]) else env.pose
            if c.kind == "forward":
                fwd = math.cos(before.yaw) * (after.x - before.x) + math.sin(before.yaw) * (after.y - before.y)
                assert abs(c.amount - 100 * fwd) <= 2.5 + 1e-6
            elif c.kind in ("left", "right"):
                dyaw = math.degrees(math.remainder(after.yaw - before.yaw, 2 * math.pi))
                assert abs(c.amount - abs(dyaw)) <= 2.5 + 1e-6 and (dyaw > 0) == (c.kind == "left")
        assert r["labels"][-1].nav_action == "stop"
        assert len(pos) == len(r["labels"]) + 1
    finally:
        env.close()


@pytest.mark.parametrize("task", ["distinguish", "go_to", "go_avoid", "unload"])
def test_quard_expert_does_the_scored_task(task):
    from mobilevla.tasks.quard import quard_episode

    env = MobileVLAEnv(SimConfig(render=False))
    try:
        for i in range(2):
            ep = quard_episode(task, "train", i)
            r = run_expert(env, ep)
            assert r["success"], (task, i, r["steps"], r["info"]["skill"])
            assert r["steps"] < ep.max_steps
            if task == "unload":
                assert any(l.skill and l.skill["name"] == "unload" for l in r["labels"])
                assert r["info"]["held_object"] is None
            if task == "distinguish":  # turned in place, did not walk to the target
                assert math.dist((ep.start.x, ep.start.y), (env.pose.x, env.pose.y)) < 0.2
    finally:
        env.close()


def test_chase_view_is_not_blank_next_to_a_wall():
    ep = EpisodeSpec(episode_id="chase", scene_seed=0, robot="go2", start=Pose2D(0.45, 2.5, 0.0), goal_xy=(4.0, 4.0),
                     scene_options=EMPTY, max_steps=50)
    env = MobileVLAEnv(SimConfig(image_size=64, n_points=64))
    try:
        env.reset(options={"episode": ep})
        img = env.render_view("chase", 96)
        assert img.shape == (96, 96, 3)
        assert img.reshape(-1, 3).std(axis=0).max() > 10.0  # not a uniform grey wall interior
        look, dist, _, _ = env._chase_pose()
        assert dist < 1.0  # pulled in: the wall is 0.45 m behind the robot
    finally:
        env.close()
