"""The official Unitree SDK clients drive the simulated robots: our twin answers the SDK's
``sport`` / loco / ``arm`` RPC services over DDS on loopback in another process, backed by the
MuJoCo simulator stepped in real time, and our runtime drives it through ``SportClient`` /
``LocoClient`` / ``G1ArmActionClient`` with the simulator's rendered camera."""

import json
import math
import os
import random
import subprocess
import sys
import threading
import time

import pytest

pytest.importorskip("unitree_sdk2py")
pytest.importorskip("mujoco")
pytestmark = pytest.mark.robot

from mobilevla.deploy.backends import ScriptedBackend  # noqa: E402
from mobilevla.deploy.client import PolicyClient  # noqa: E402
from mobilevla.deploy.config import RuntimeConfig, ServerConfig  # noqa: E402
from mobilevla.deploy.robots import make_controller  # noqa: E402
from mobilevla.deploy.runtime import RobotRuntime  # noqa: E402
from mobilevla.deploy.server import PolicyServer, ServerHandle, run_server_in_thread  # noqa: E402
from mobilevla.types import TaskAction  # noqa: E402

DOMAIN = random.Random(os.getpid()).randint(100, 200)  # one DDS domain per test process (SDK limit)


class Twin:
    def __init__(self, robot, log):
        self.log = log
        self.frames = str(log.with_suffix(".frames.npz"))
        # fork+exec (not a bare fork): the test process may already hold a MuJoCo renderer
        self.p = subprocess.Popen([sys.executable, "-m", "mobilevla.deploy.dds_twin", "--robot", robot, "--domain",
                                   str(DOMAIN), "--interface", "lo", "--log", str(log), "--duration", "60",
                                   "--frames", self.frames],
                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        t0 = time.monotonic()
        for line in self.p.stdout:
            if line.startswith("READY"):
                self.ready = line
                break
            if time.monotonic() - t0 > 60:
                break
        else:
            raise RuntimeError("the DDS twin did not start")

    def events(self):
        if not self.log.exists():
            return []
        return [json.loads(l) for l in self.log.read_text().splitlines() if l.strip()]

    def close(self):
        self.p.terminate()  # SIGTERM: the twin logs a last "close" record with the final sim pose
        try:
            self.p.wait(10)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait(5)


def test_sport_client_drives_the_simulated_go2_and_watchdog_stops_it(tmp_path):
    twin = Twin("go2", tmp_path / "go2.jsonl")
    # a scripted policy (``serve --scripted``) so that the robot is sure to walk: forward while turning;
    # the real tiny model drives the simulator in tests/test_deploy_runtime.py (it mostly stands still)
    backend = ScriptedBackend([TaskAction(0.5, 0.0, 0.2), TaskAction(0.4, 0.1, 0.0)])
    server = ServerHandle(PolicyServer(backend, ServerConfig(port=0))).start()
    try:
        ctl = make_controller("go2", network_interface="lo", domain_id=DOMAIN, twin_frames=twin.frames)
        cfg = RuntimeConfig(watchdog_s=0.5, control_rate_hz=8, max_duration_s=15, give_up_after_s=1.5,
                            reconnect_initial_s=0.1, reconnect_max_s=0.2, request_timeout_s=1.0)
        rt = RobotRuntime(ctl, PolicyClient(server.url), "walk forward to the door", cfg)
        out = {}
        th = threading.Thread(target=lambda: out.setdefault("res", rt.run()))
        th.start()
        while len(out) == 0 and len([e for e in twin.events() if e["api_id"] not in (1004, 1002)]) < 8:
            time.sleep(0.05)
        t_kill = time.time()
        odom_at_kill = ctl.state.pose() if ctl.state is not None else None
        server.stop(kill=True)  # the GPU box dies mid-episode
        th.join(20)
        res = out["res"]
        frames_read = ctl.camera.reads if ctl.camera is not None else 0
        frame = ctl.camera.last_frame
    finally:
        server.stop()
        twin.close()
    ev = twin.events()
    ids = [e["api_id"] for e in ev]
    assert ids[:2] == [1004, 1002]  # StandUp, BalanceStand through the official client
    sent = [r.action for r in res.records]
    # every decision reached the twin as the SDK call its behavior maps to
    moves = [json.loads(e["parameter"]) for e in ev if e["api_id"] == 1008]
    loco = [a for a in sent if a.behavior in ("locomotion", "crawl")]
    assert len(moves) == len(loco)
    for m, a in zip(moves, loco):
        assert (m["x"], m["y"], m["z"]) == pytest.approx((a.vx, a.vy, a.omega)) or a.behavior == "crawl"
    assert all(ctl.limits.contains(a) for a in sent)
    # after the kill: a StopMove reached the twin within the watchdog deadline (+ DDS slack)
    stops_after = [e for e in ev if e["api_id"] == 1003 and e["t"] >= t_kill]
    assert stops_after and stops_after[0]["t"] - t_kill < cfg.watchdog_s + 0.5
    assert "unreachable" in res.ended_by and res.steps >= 8
    # the robot moved in the simulator: the MuJoCo pose the twin logged changed while Moves came in,
    # by about what the commands ask for (walls may block part of it)
    move_ev = [e for e in ev if e["api_id"] == 1008]
    p0, p1 = move_ev[0]["pose"], stops_after[0]["pose"]
    travelled = math.hypot(p1[0] - p0[0], p1[1] - p0[1])
    turned = abs(math.remainder(p1[2] - p0[2], 2 * math.pi))
    dts = [min(b["t"] - a["t"], 1.0) for a, b in zip(move_ev, move_ev[1:] + stops_after[:1])]
    want_xy = sum(math.hypot(m["x"], m["y"]) * dt for m, dt in zip(moves, dts))
    want_yaw = abs(sum(m["z"] * dt for m, dt in zip(moves, dts)))
    print(f"sim pose {p0} -> {p1}: travelled {travelled:.3f} m (commanded {want_xy:.3f}), turned {turned:.3f} rad (commanded {want_yaw:.3f})")
    assert travelled + turned > 0.05
    assert travelled > 0.3 * want_xy - 0.05 and travelled < 1.5 * want_xy + 0.1
    # the DDS odometry (rt/sportmodestate) the controller received is the simulator pose
    assert odom_at_kill is not None
    near = min(move_ev, key=lambda e: abs(e["t"] - t_kill))
    assert math.hypot(odom_at_kill.x - near["pose"][0], odom_at_kill.y - near["pose"][1]) < 0.3
    # after the StopMove the simulated base stands still (the Go2 would otherwise hold a Move for 1 s)
    final = [e for e in ev if e["service"] == "twin" and e["parameter"] == "close"][-1]
    assert math.hypot(final["pose"][0] - p1[0], final["pose"][1] - p1[1]) < 0.12
    # the runtime's camera was the simulator's rendered RGB-D camera
    assert frames_read >= res.steps and frame.seq > 0 and frame.rgb.std() > 1 and (frame.depth > 0).mean() > 0.3
    assert ctl.robot_T_camera[2, 3] == pytest.approx(0.30, abs=0.02)


def test_loco_and_arm_clients_drive_the_simulated_g1(tmp_path):
    twin = Twin("g1", tmp_path / "g1.jsonl")
    script = [TaskAction(0.3, 0.0, 0.2), TaskAction(0.3, 0.0, 0.2), TaskAction(0.0, 0.0, 0.0, "reach"),
              TaskAction(0.0, 0.0, 0.0, "grasp"), TaskAction(0.2, 0.0, 0.0, "transport"), TaskAction(0.0, 0.0, 0.0, "place"),
              TaskAction(9.0, 0.0, 0.0), TaskAction(0.0, 0.0, 0.0, "stop")]
    try:
        with run_server_in_thread(ScriptedBackend(script), ServerConfig(port=0)) as h:
            ctl = make_controller("g1", network_interface="lo", domain_id=DOMAIN, twin_frames=twin.frames)
            res = RobotRuntime(ctl, PolicyClient(h.url), "pick up the cup", RuntimeConfig(control_rate_hz=10, max_steps=8)).run()
    finally:
        twin.close()
    assert res.steps == 8
    ev = twin.events()
    assert ev[0]["api_id"] == 7101 and json.loads(ev[0]["parameter"])["data"] == 200  # Start
    vel = [json.loads(e["parameter"]) for e in ev if e["api_id"] == 7105]
    moving = [v["velocity"] for v in vel if any(v["velocity"])]
    assert moving == [pytest.approx([0.3, 0.0, 0.2])] * 2 + [pytest.approx([0.2, 0.0, 0.0]), pytest.approx([ctl.limits.vx[1], 0.0, 0.0])]
    arm = [json.loads(e["parameter"])["data"] for e in ev if e["service"] == "arm" and e["api_id"] == 7106]
    from unitree_sdk2py.g1.arm.g1_arm_action_client import action_map

    assert arm == [action_map["right hand up"], action_map["shake hand"], action_map["release arm"]]
    # the loco commands moved the simulated G1, and its head camera (pitched down) fed the runtime
    final = [e for e in ev if e["service"] == "twin" and e["parameter"] == "close"][-1]
    first = [e for e in ev if e["api_id"] == 7105][0]
    assert math.hypot(final["pose"][0] - first["pose"][0], final["pose"][1] - first["pose"][1]) > 0.05
    assert ctl.robot_T_camera[2, 3] == pytest.approx(1.25, abs=0.05) and ctl.robot_T_camera[2, 2] < -0.3
