"""The robot-side runtime against a real server on loopback: the real tiny model driving the
kinematic twin, safety on scripted commands, the server killed mid-episode (the watchdog
stops the robot) and reconnection with backoff."""

import socket
import threading
import time

import pytest

from mobilevla.deploy.backends import MobileVLABackend, ScriptedBackend
from mobilevla.deploy.client import PolicyClient
from mobilevla.deploy.config import RuntimeConfig, ServerConfig
from mobilevla.deploy.latency import STAGES
from mobilevla.deploy.robots import make_controller
from mobilevla.deploy.runtime import RobotRuntime
from mobilevla.deploy.server import PolicyServer, ServerHandle, run_server_in_thread
from mobilevla.deploy.testing import build_tiny_checkpoint
from mobilevla.types import TaskAction


def test_real_model_drives_the_sim_twin(tmp_path):
    backend = MobileVLABackend.from_checkpoint(str(build_tiny_checkpoint(tmp_path / "ckpt")))
    with run_server_in_thread(backend, ServerConfig(port=0)) as h:
        ctl = make_controller("sim", robot="go2")
        res = RobotRuntime(ctl, PolicyClient(h.url), "walk to the door", RuntimeConfig(control_rate_hz=0, max_steps=6)).run()
    assert res.steps == 6 and res.ended_by == "max_steps" and len(ctl.commands) == 6
    for rec, sent in zip(res.records, ctl.commands):
        assert rec.action == sent and ctl.limits.contains(sent) and sent.behavior in ctl.behaviors | {"stop"}
        assert set(rec.latency.stages) == set(STAGES)
        assert abs(sum(rec.latency.stages.values()) - rec.latency.total) < 0.05 * rec.latency.total + 0.5
    assert res.latency.summary()["inference"]["mean"] > 0


def test_safety_applies_to_scripted_commands():
    script = [TaskAction(5.0, 0.0, 0.0), TaskAction(float("nan"), 0.0, 0.0), TaskAction(0.2, 0.0, 0.0, "grasp"),
              TaskAction(0.2, 0.1, 0.3, "crawl")]
    with run_server_in_thread(ScriptedBackend(script), ServerConfig(port=0)) as h:
        ctl = make_controller("sim", robot="go2")
        res = RobotRuntime(ctl, PolicyClient(h.url), "go", RuntimeConfig(control_rate_hz=0, max_steps=4)).run()
    lim = ctl.limits
    assert ctl.commands == [TaskAction(lim.vx[1], 0.0, 0.0), TaskAction.stop(), TaskAction.stop(), TaskAction(0.2, 0.1, 0.3, "crawl")]
    assert res.safety_counts == {"clamped": 1, "non_finite": 1, "unsupported_behavior": 1}


class _StopLog:
    """Wraps a controller's stop() to time-stamp each call."""

    def __init__(self, ctl):
        self.times = []
        orig = ctl.stop

        def stop():
            self.times.append(time.monotonic())
            orig()

        ctl.stop = stop


def test_server_killed_mid_episode_stops_the_robot_then_reconnects():
    backend = ScriptedBackend([TaskAction(0.4, 0.0, 0.0)])
    first = ServerHandle(PolicyServer(backend, ServerConfig(port=0))).start()
    port = first.port
    ctl = make_controller("sim", robot="go2")
    stops = _StopLog(ctl)
    cfg = RuntimeConfig(watchdog_s=0.3, control_rate_hz=20, max_duration_s=8.0, reconnect_initial_s=0.05,
                        reconnect_max_s=0.2, request_timeout_s=1.0)
    rt = RobotRuntime(ctl, PolicyClient(f"ws://127.0.0.1:{port}"), "go", cfg)
    out = {}
    th = threading.Thread(target=lambda: out.setdefault("res", rt.run()))
    th.start()
    try:
        while not ctl.commands:
            time.sleep(0.01)
        time.sleep(0.3)
        n_before = len(ctl.commands)
        t_kill = time.monotonic()
        first.stop(kill=True)
        time.sleep(1.0)
        assert len(ctl.commands) == n_before  # no command without a server
        assert stops.times and stops.times[0] - t_kill < cfg.watchdog_s + 0.5
        assert ctl.twin.state.vx == 0.0  # the twin is standing still
        second = ServerHandle(PolicyServer(backend, ServerConfig(port=port))).start()
        try:
            for _ in range(300):
                if len(ctl.commands) > n_before + 3:
                    break
                time.sleep(0.01)
            assert len(ctl.commands) > n_before + 3  # reconnected and driving again
        finally:
            rt.request_stop()
            th.join(10)
            second.stop()
    finally:
        first.stop()
    res = out["res"]
    assert res.reconnects >= 1 and res.connection_failures >= 1


def test_unreachable_server_gives_up_after_the_deadline():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there
    ctl = make_controller("sim", robot="go2")
    cfg = RuntimeConfig(give_up_after_s=0.5, reconnect_initial_s=0.05, reconnect_max_s=0.1)
    res = RobotRuntime(ctl, PolicyClient(f"ws://127.0.0.1:{port}", open_timeout_s=0.5), "go", cfg).run()
    assert res.steps == 0 and "unreachable" in res.ended_by and res.connection_failures >= 3
    assert ctl.commands == []
