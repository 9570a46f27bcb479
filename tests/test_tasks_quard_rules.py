"""QUARD success rules (reference.md section 4) on hand-made state sequences."""

from __future__ import annotations

import math

import pytest

from mobilevla.tasks.quard_rules import QUARD_TASKS, QuardGoal, QuardState, facing, quard_success, time_limit_steps


def walk(points, gait="walk", yaw=0.0):
    return [QuardState(x, y, yaw, gait) for x, y in points]


def test_go_to_latches_within_1m_planar_and_needs_no_stop():
    g = QuardGoal("go_to", (5.0, 0.0))
    ok, k = quard_success(g, walk([(0, 0), (3.9, 0), (4.05, 0), (0, 0)]))
    assert ok and k == 2  # latched at step 2, leaving again does not undo it
    assert quard_success(g, walk([(0, 0), (4.0, 0)])) == (False, None)  # exactly 1.0 m: strict


def test_go_through_needs_the_gate_crossed_and_the_point_past_it():
    g = QuardGoal("go_through", (2.0, 0.0), opening_half_width_m=0.5)
    assert g.success_point == pytest.approx((3.0, 0.0))
    ok, _ = quard_success(g, walk([(0, 0), (1.5, 0), (2.5, 0), (2.9, 0)]))
    assert ok
    # reaching the point by going around the gate (crossing the plane outside the opening) fails
    around = walk([(0, 0), (1.5, 1.5), (2.5, 1.5), (2.9, 0.9), (2.95, 0.3)])
    assert not quard_success(g, around)[0]
    # the task axis rotates the offset: gate faced along +y
    gy = QuardGoal("go_through", (0.0, 2.0), axis_yaw=math.pi / 2)
    assert gy.success_point == pytest.approx((0.0, 3.0))
    assert quard_success(gy, walk([(0, 0), (0, 1.8), (0, 2.2), (0, 2.9)]))[0]


def test_crawl_needs_the_crawl_gait_under_the_bar():
    g = QuardGoal("crawl", (2.0, 0.0), band_half_depth_m=0.3)
    pts = [(0, 0), (1.5, 0), (1.9, 0), (2.1, 0), (2.6, 0), (3.2, 0)]
    crawl = [QuardState(x, y, 0.0, "crawl" if 1.7 <= x <= 2.3 else "walk") for x, y in pts]
    assert quard_success(g, crawl)[0]
    assert not quard_success(g, walk(pts))[0]
    mixed = [QuardState(x, y, 0.0, "crawl" if x == 1.9 else "walk") for x, y in pts]
    assert not quard_success(g, mixed)[0]  # walked under the bar for part of it


def test_unload_needs_the_ball_released_within_10cm_of_the_tray():
    g = QuardGoal("unload", (1.0, 1.0))
    held = QuardState(0.6, 1.0, 0.0, ball_xy=(1.0, 1.0), ball_held=True)
    near = QuardState(0.6, 1.0, 0.0, ball_xy=(1.05, 1.05), ball_held=False)
    far = QuardState(0.6, 1.0, 0.0, ball_xy=(1.11, 1.0), ball_held=False)
    assert not quard_success(g, [held])[0]
    assert quard_success(g, [held, near])[0]
    assert not quard_success(g, [held, far])[0]


def test_distinguish_is_facing_the_target():
    target = (3.0, 0.0)
    assert facing(target, QuardState(0, 0.15, 0.0))  # lateral offset 0.15 m
    assert facing(target, QuardState(0, 0, math.radians(4.0)))  # within 5 degrees
    assert not facing(target, QuardState(0, 0, math.radians(8.0)))  # lateral 0.42 m, 8 degrees
    assert not facing(target, QuardState(0, 0, math.pi))  # behind
    g = QuardGoal("distinguish", target)
    assert quard_success(g, [QuardState(0, 0, 1.0), QuardState(0, 0, 0.02)]) == (True, 1)


def test_time_limits():
    assert time_limit_steps("go_to", 0.25) == 80
    assert time_limit_steps("unload", 0.25) == 60 and time_limit_steps("go_through", 0.25) == 60
    assert set(QUARD_TASKS) == {"distinguish", "go_to", "go_avoid", "go_through", "crawl", "unload"}
    with pytest.raises(ValueError, match="unknown QUARD task"):
        QuardGoal("dance", (0, 0))
