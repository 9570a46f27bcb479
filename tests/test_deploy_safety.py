"""Safety filter, watchdog, backoff, preprocessing and the latency summary."""

import math
import time

import numpy as np
import pytest

from mobilevla.deploy.latency import STAGES, LatencyRecord, LatencyStats, percentile
from mobilevla.deploy.preprocess import Preprocessor, camera_mount, depth_to_points, resize_nearest, subsample
from mobilevla.deploy.safety import Backoff, SafetyFilter, Watchdog, intersect_limits
from mobilevla.types import CameraIntrinsics, Observation, TaskAction, VelocityLimits

LIM = VelocityLimits(vx=(-0.5, 1.0), vy=(-0.3, 0.3), omega=(-1.0, 1.0))


def test_clamp_and_stop_rules():
    f = SafetyFilter(LIM, frozenset({"locomotion", "stop", "crawl"}))
    a, ev = f(TaskAction(3.0, -2.0, 0.5))
    assert a == TaskAction(1.0, -0.3, 0.5) and [e.kind for e in ev] == ["clamped"]
    for bad in (float("nan"), float("inf"), -float("inf")):
        a, ev = f(TaskAction(0.2, bad, 0.0, "crawl"))
        assert a == TaskAction.stop() and ev[0].kind == "non_finite"
    a, ev = f(TaskAction(0.2, 0.0, 0.0, "grasp"))
    assert a == TaskAction.stop() and ev[0].kind == "unsupported_behavior"
    a, ev = f(TaskAction(0.2, 0.1, -0.1, "crawl"))
    assert a == TaskAction(0.2, 0.1, -0.1, "crawl") and ev == []
    assert f.counts == {"clamped": 1, "non_finite": 3, "unsupported_behavior": 1}


def test_intersect_limits_takes_the_tighter_bound():
    other = VelocityLimits(vx=(-1.0, 0.6), vy=(0.5, 0.9), omega=(-2.0, 2.0))
    i = intersect_limits(LIM, other)
    assert i.vx == (-0.5, 0.6) and i.vy == (0.0, 0.0) and i.omega == (-1.0, 1.0)
    assert intersect_limits(LIM, None) == LIM


def test_watchdog_stops_once_per_lapse_and_never_before_the_deadline():
    stops = []
    wd = Watchdog(0.15, lambda: stops.append(time.monotonic())).start()
    try:
        time.sleep(0.3)
        assert stops == []  # not armed before the first command
        wd.feed()
        t_feed = time.monotonic()
        for _ in range(200):
            if stops:
                break
            time.sleep(0.01)
        assert len(stops) == 1 and stops[0] - t_feed >= 0.15
        time.sleep(0.3)
        assert len(stops) == 1  # one stop per lapse
        for _ in range(10):  # fed in time: no stop
            wd.feed()
            time.sleep(0.03)
        assert len(stops) == 1
        for _ in range(200):
            if len(stops) == 2:
                break
            time.sleep(0.01)
        assert wd.trips == 2
    finally:
        wd.close()


def test_watchdog_survives_a_failing_stop():
    calls = []

    def bad():
        calls.append(1)
        raise RuntimeError("boom")

    wd = Watchdog(0.05, bad).start()
    wd.feed()
    for _ in range(100):
        if calls:
            break
        time.sleep(0.01)
    wd.feed()
    for _ in range(100):
        if len(calls) == 2:
            break
        time.sleep(0.01)
    wd.close()
    assert len(calls) == 2


def test_backoff_doubles_caps_and_resets():
    b = Backoff(0.2, 1.0)
    assert [b.next() for _ in range(5)] == [0.2, 0.4, 0.8, 1.0, 1.0]
    b.reset()
    assert b.next() == 0.2


def test_depth_to_points_flat_wall():
    K = CameraIntrinsics.from_fov(16, 12, 60.0)
    depth = np.full((12, 16), 2.0, np.float32)
    depth[0, 0] = 0.0  # invalid pixel dropped
    depth[0, 1] = np.nan
    pts = depth_to_points(depth, K)
    assert pts.shape == (16 * 12 - 2, 3) and pts.dtype == np.float32
    np.testing.assert_allclose(pts[:, 2], 2.0)
    # principal point maps to the optical axis; right of it is +x in the camera frame
    assert pts[:, 0].max() > 0 > pts[:, 0].min()
    # robot frame: wall 2 m ahead (x), camera 0.3 m up, left of the image is +y
    robot = depth_to_points(depth, K, camera_mount(0.3))
    np.testing.assert_allclose(robot[:, 0], 2.0, atol=1e-5)
    assert abs(robot[:, 2].mean() - 0.3) < 0.05
    # intrinsics given for twice the resolution are scaled
    K2 = CameraIntrinsics.from_fov(32, 24, 60.0)
    np.testing.assert_allclose(depth_to_points(np.full((12, 16), 2.0, np.float32), K2)[:, 2], 2.0)


def test_subsample_resize_and_preprocessor_history():
    rng = np.random.default_rng(0)
    assert subsample(np.ones((10, 3), np.float32), 4, rng).shape == (4, 3)
    assert subsample(np.ones((2, 3), np.float32), 5, rng).shape == (5, 3)
    assert subsample(np.zeros((0, 3), np.float32), 5, rng).shape == (5, 3)
    img = np.arange(16, dtype=np.uint8).reshape(4, 4)
    np.testing.assert_array_equal(resize_nearest(img, 2, 2), [[0, 2], [8, 10]])
    spec = {"rgb": {"dtype": "uint8", "shape": [2, 8, 8, 3]}, "depth": {"dtype": "float32", "shape": [2, 8, 8]},
            "points": {"dtype": "float32", "shape": [32, 3]}}
    pre = Preprocessor(spec, camera_mount(0.3))
    K = CameraIntrinsics.from_fov(16, 16, 60.0)

    def obs(v):
        return Observation(rgb=np.full((1, 16, 16, 3), v, np.uint8), depth=np.full((1, 16, 16), 1.5, np.float32), intrinsics=K)

    w1 = pre(obs(1))
    assert w1["rgb"].shape == (2, 8, 8, 3) and (w1["rgb"] == 1).all()  # history filled with the first frame
    w2 = pre(obs(2))
    assert (w2["rgb"][0] == 1).all() and (w2["rgb"][1] == 2).all()
    assert w2["points"].shape == (32, 3) and w2["points_frame"] == "robot"
    np.testing.assert_allclose(w2["points"][:, 0], 1.5, atol=1e-5)


def test_latency_record_and_table():
    client = {"serialise": 1.0, "rtt": 10.0, "deserialise": 0.5}
    server = {"decode_request": 0.5, "queue": 1.0, "inference": 5.0, "action_decoding": 1.0, "server_total": 7.5, "batch_size": 2}
    r = LatencyRecord.from_parts(2.0, client, server, 0.7, 0.1, 14.3)
    assert r.stages == {"preprocess": 2.0, "serialise": 1.5, "network": 2.5, "inference": 6.0, "decoding": 1.5,
                        "transmission": 0.7, "handoff": 0.1}
    assert math.isclose(sum(r.stages.values()), 14.3) and r.batch_size == 2
    st = LatencyStats()
    for t in (10.0, 20.0, 30.0):
        st.add(LatencyRecord(dict.fromkeys(STAGES, t / 7), t))
    s = st.summary()
    assert s["total"]["mean"] == 20.0 and s["total"]["p50"] == 20.0 and s["total"]["std"] == 10.0
    table = st.table("Workspace")
    assert "| Workspace | 3 | 20.0 ± 10.0 |" in table and all(f"| {n} |" in table for n in STAGES)
    assert percentile([1, 2, 3, 4], 50) == 2.5


def test_an_empty_behavior_set_allows_only_stop():
    f = SafetyFilter(LIM, frozenset())  # e.g. the server and the robot share no behavior
    for b in ("dance", "grasp", "moonwalk", "locomotion"):
        a, ev = f(TaskAction(0.2, 0.0, 0.0, b))
        assert a == TaskAction.stop() and [e.kind for e in ev] == ["unsupported_behavior"], b
    assert f(TaskAction(0.0, 0.0, 0.0, "stop"))[0] == TaskAction.stop()
    anything = SafetyFilter(LIM, None)  # None (not empty) means any behavior
    assert anything(TaskAction(0.2, 0.0, 0.0, "dance"))[0] == TaskAction(0.2, 0.0, 0.0, "dance")


def test_zero_is_always_reachable():
    from mobilevla.deploy.safety import UnsafeLimits, check_reaches_zero

    f = SafetyFilter(LIM, None)
    assert f(TaskAction(0.0, 0.0, 0.0, "locomotion"))[0] == TaskAction(0.0, 0.0, 0.0, "locomotion")
    assert f(TaskAction(0.9, 0.2, 0.5, "stop"))[0] == TaskAction.stop()  # a stop never carries motion
    away = VelocityLimits(vx=(0.9, 1.5), vy=(-0.3, 0.3), omega=(-1.0, 1.0))
    with pytest.raises(UnsafeLimits, match=r"vx range \[0.9, 1.5\] excludes 0"):
        SafetyFilter(away, None)
    with pytest.raises(UnsafeLimits, match="omega"):
        check_reaches_zero(VelocityLimits((-1.0, 1.0), (-1.0, 1.0), (-2.0, -0.5)), "server")
    with pytest.raises(UnsafeLimits):
        check_reaches_zero(VelocityLimits((-1.0, float("nan")), (-1.0, 1.0), (-1.0, 1.0)), "server")
    # disjoint ranges intersect to standing still, which holds 0
    assert check_reaches_zero(intersect_limits(LIM, VelocityLimits((2.0, 3.0), (-1.0, 1.0), (-1.0, 1.0))), "x").vx == (0.0, 0.0)
