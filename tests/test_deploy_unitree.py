"""The official Unitree SDK clients drive the simulated robots: our twin answers the SDK's
``sport`` / loco / ``arm`` RPC services over DDS on loopback in another process, and our
runtime drives it through ``SportClient`` / ``LocoClient`` / ``G1ArmActionClient``."""

import json
import os
import random
import subprocess
import sys
import threading
import time

import pytest

pytest.importorskip("unitree_sdk2py")
pytestmark = pytest.mark.robot

from mobilevla.deploy.backends import MobileVLABackend, ScriptedBackend  # noqa: E402
from mobilevla.deploy.client import PolicyClient  # noqa: E402
from mobilevla.deploy.config import RuntimeConfig, ServerConfig  # noqa: E402
from mobilevla.deploy.robots import make_controller  # noqa: E402
from mobilevla.deploy.runtime import RobotRuntime  # noqa: E402
from mobilevla.deploy.server import PolicyServer, ServerHandle, run_server_in_thread  # noqa: E402
from mobilevla.deploy.testing import build_tiny_checkpoint  # noqa: E402
from mobilevla.types import TaskAction  # noqa: E402

DOMAIN = random.Random(os.getpid()).randint(100, 200)  # one DDS domain per test process (SDK limit)


class Twin:
    def __init__(self, robot, log):
        self.log = log
        self.p = subprocess.Popen([sys.executable, "-m", "mobilevla.deploy.dds_twin", "--robot", robot, "--domain",
                                   str(DOMAIN), "--interface", "lo", "--log", str(log), "--duration", "60"],
                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        for line in self.p.stdout:
            if line.startswith("READY"):
                break
        else:
            raise RuntimeError("the DDS twin did not start")

    def events(self):
        if not self.log.exists():
            return []
        return [json.loads(l) for l in self.log.read_text().splitlines() if l.strip()]

    def close(self):
        self.p.terminate()
        self.p.wait(10)


def test_sport_client_drives_the_simulated_go2_and_watchdog_stops_it(tmp_path):
    twin = Twin("go2", tmp_path / "go2.jsonl")
    backend = MobileVLABackend.from_checkpoint(str(build_tiny_checkpoint(tmp_path / "ckpt")))
    server = ServerHandle(PolicyServer(backend, ServerConfig(port=0))).start()
    try:
        ctl = make_controller("go2", network_interface="lo", domain_id=DOMAIN)
        cfg = RuntimeConfig(watchdog_s=0.5, control_rate_hz=8, max_duration_s=15, give_up_after_s=1.5,
                            reconnect_initial_s=0.1, reconnect_max_s=0.2, request_timeout_s=1.0)
        rt = RobotRuntime(ctl, PolicyClient(server.url), "walk forward to the door", cfg)
        out = {}
        th = threading.Thread(target=lambda: out.setdefault("res", rt.run()))
        th.start()
        while len(out) == 0 and len([e for e in twin.events() if e["api_id"] not in (1004, 1002)]) < 8:
            time.sleep(0.05)
        t_kill = time.time()
        server.stop(kill=True)  # the GPU box dies mid-episode
        th.join(20)
        res = out["res"]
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
    stops_after = [e["t"] for e in ev if e["api_id"] == 1003 and e["t"] >= t_kill]
    assert stops_after and stops_after[0] - t_kill < cfg.watchdog_s + 0.5
    assert "unreachable" in res.ended_by and res.steps >= 8


def test_loco_and_arm_clients_drive_the_simulated_g1(tmp_path):
    twin = Twin("g1", tmp_path / "g1.jsonl")
    script = [TaskAction(0.3, 0.0, 0.2), TaskAction(0.3, 0.0, 0.2), TaskAction(0.0, 0.0, 0.0, "reach"),
              TaskAction(0.0, 0.0, 0.0, "grasp"), TaskAction(0.2, 0.0, 0.0, "transport"), TaskAction(0.0, 0.0, 0.0, "place"),
              TaskAction(9.0, 0.0, 0.0), TaskAction(0.0, 0.0, 0.0, "stop")]
    try:
        with run_server_in_thread(ScriptedBackend(script), ServerConfig(port=0)) as h:
            ctl = make_controller("g1", network_interface="lo", domain_id=DOMAIN)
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
