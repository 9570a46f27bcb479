"""The robot-side runtime against a real server on loopback: the real tiny model driving the
MuJoCo simulator (in-process and through ``mobilevla robot run --robot sim``), every request
naming the simulated robot (a Go2 never gets the G1's grasp back), safety on scripted commands, the server killed mid-episode (the watchdog stops the robot) and
reconnection with backoff."""

import dataclasses
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import pytest

from mobilevla.deploy.backends import MobileVLABackend, ScriptedBackend
from mobilevla.deploy.client import PolicyClient
from mobilevla.deploy.config import RuntimeConfig, ServerConfig
from mobilevla.deploy.latency import STAGES
from mobilevla.deploy.robots import make_controller
from mobilevla.deploy.runtime import RobotRuntime
from mobilevla.deploy.server import PolicyServer, ServerHandle, run_server_in_thread
from mobilevla.deploy.testing import build_tiny_checkpoint
from mobilevla.deploy.safety import SAFETY_STOPS
from mobilevla.types import TaskAction


pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    return str(build_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "ckpt"))


def test_real_model_drives_the_simulator(tiny_ckpt):
    backend = MobileVLABackend.from_checkpoint(tiny_ckpt)
    seen = []
    with run_server_in_thread(backend, ServerConfig(port=0)) as h:
        ctl = make_controller("sim", robot="go2")
        orig = ctl.get_observation
        ctl.get_observation = lambda: seen.append(orig()) or seen[-1]
        res = RobotRuntime(ctl, PolicyClient(h.url), "walk to the door", RuntimeConfig(control_rate_hz=0, max_steps=6)).run()
    # an episode in the simulator: 6 decisions, or fewer when the policy said stop (episode over)
    assert res.ended_by in ("max_steps", "episode_done") and 1 <= res.steps <= 6 and len(ctl.commands) == res.steps
    assert res.ended_by == "max_steps" or ctl.commands[-1].behavior == "stop"
    assert ctl.last_info["step"] == res.steps  # every command stepped the simulator once
    # the runtime saw the simulator's rendered RGB-D frames (no precomputed points) with intrinsics
    obs = seen[0]
    assert obs.points is None and obs.intrinsics is not None and obs.depth.shape == obs.rgb.shape[:3]
    assert obs.rgb.std() > 1 and (obs.depth > 0).mean() > 0.5
    assert ctl.robot_T_camera[2, 3] == pytest.approx(0.30, abs=0.02)  # the Go2 camera mount the sim reports
    for rec, sent in zip(res.records, ctl.commands):
        if set(rec.safety) & SAFETY_STOPS:  # a stop made by the safety filter: stand still, the episode goes on
            assert rec.action == TaskAction.stop() and sent == TaskAction(0.0, 0.0, 0.0, "locomotion")
        else:
            assert rec.action == sent
        assert ctl.limits.contains(sent) and sent.behavior in ctl.behaviors | {"stop"}
        assert set(rec.latency.stages) == set(STAGES)
        assert abs(sum(rec.latency.stages.values()) - rec.latency.total) < 0.05 * rec.latency.total + 0.5
    assert res.latency.summary()["inference"]["mean"] > 0


def test_preprocessing_runs_on_rendered_frames():
    """depth -> points with the intrinsics and the mount the simulator reports gives the
    simulator's own robot-frame point cloud."""
    from mobilevla.deploy.preprocess import depth_to_points
    from mobilevla.sim import MobileVLAEnv, SimConfig

    ctl = make_controller("sim", robot="go2")
    ctl.connect()
    try:
        ctl.send_command(TaskAction(0.5, 0.0, 0.3))
        ours = depth_to_points(ctl.get_observation().depth[-1], ctl.get_observation().intrinsics, ctl.robot_T_camera)
        env = MobileVLAEnv(SimConfig(image_size=64))
        obs, _ = env.reset(options={"episode": ctl.episode})
        env.step(TaskAction(0.5, 0.0, 0.3))
        sim_pts = env.step(TaskAction(0.0, 0.0, 0.0))[0]  # a frame with the sim's own points
        env.close()
    finally:
        ctl.disconnect()
    ref = depth_to_points(sim_pts.depth[-1], sim_pts.intrinsics, sim_pts.extras["cam_to_robot"])
    assert len(ours) > 1000 and len(ref) > 1000
    lo, hi = sim_pts.points[:, :3].min(0), sim_pts.points[:, :3].max(0)
    assert ref.min(0) == pytest.approx(lo, abs=0.05) and ref.max(0) == pytest.approx(hi, abs=0.05)


def test_cli_robot_run_sim_against_a_real_server(tiny_ckpt, tmp_path):
    backend = MobileVLABackend.from_checkpoint(tiny_ckpt)
    lat = tmp_path / "latency.json"
    with run_server_in_thread(backend, ServerConfig(port=0)) as h:
        env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
        p = subprocess.run([sys.executable, "-c", "import sys; from mobilevla.cli import main; sys.exit(main())", "robot", "run",
                            "--server", h.url, "--robot", "sim", "--instruction", "walk to the door", "--steps", "5",
                            "--rate", "0", "--latency-out", str(lat)],
                           capture_output=True, text=True, timeout=90, env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    out = json.loads(lat.read_text())
    assert out["ended_by"] in ("max_steps", "episode_done") and 1 <= out["decisions"] <= 5
    info = out["robot_info"]
    assert info["sim_steps"] == out["decisions"] and math.isfinite(info["geodesic_distance_m"])
    assert "step    0" in p.stdout and "robot: " in p.stdout


def test_safety_applies_to_scripted_commands():
    script = [TaskAction(5.0, 0.0, 0.0), TaskAction(float("nan"), 0.0, 0.0), TaskAction(0.2, 0.0, 0.0, "grasp"),
              TaskAction(0.2, 0.1, 0.3, "crawl")]
    with run_server_in_thread(ScriptedBackend(script), ServerConfig(port=0)) as h:
        ctl = make_controller("sim", robot="go2")  # the policy's stop would end the episode
        res = RobotRuntime(ctl, PolicyClient(h.url), "go", RuntimeConfig(control_rate_hz=0, max_steps=4)).run()
    lim = ctl.limits
    hold = TaskAction(0.0, 0.0, 0.0, "locomotion")  # a safety stop stands still; it is not the policy's stop
    assert ctl.commands == [TaskAction(lim.vx[1], 0.0, 0.0), hold, hold, TaskAction(0.2, 0.1, 0.3, "crawl")]
    assert res.safety_counts == {"clamped": 1, "non_finite": 1, "unsupported_behavior": 1}
    assert res.ended_by == "max_steps" and not ctl.done  # the safety stops did not end (and score) the episode
    assert ctl.last_info["step"] == 4 and ctl.last_info["skill"]["name"] == "crawl"  # the simulator crawled


def test_only_the_policys_stop_ends_a_simulated_episode():
    script = [TaskAction(0.2, 0.0, 0.0, "grasp"), TaskAction(0.2, 0.0, 0.0), TaskAction(0.4, 0.0, 0.0, "stop")]
    with run_server_in_thread(ScriptedBackend(script), ServerConfig(port=0)) as h:
        ctl = make_controller("sim", robot="go2")
        res = RobotRuntime(ctl, PolicyClient(h.url), "go", RuntimeConfig(control_rate_hz=0, max_steps=10)).run()
    assert res.ended_by == "episode_done" and res.steps == 3
    assert ctl.commands[0].behavior == "locomotion" and ctl.commands[-1] == TaskAction.stop()  # stop carries no motion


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
        n_at_kill = len(ctl.commands)
        t_kill = time.monotonic()
        first.stop(kill=True)

        while not any(t >= t_kill for t in stops.times) and time.monotonic() - t_kill < cfg.watchdog_s + 0.5:
            time.sleep(0.005)
        first_stop = min((t for t in stops.times if t >= t_kill), default=None)
        assert first_stop is not None and first_stop - t_kill < cfg.watchdog_s + 0.5
        n_before = len(ctl.commands)  # a reply already on its way at the kill may still be executed
        assert n_before <= n_at_kill + 1
        time.sleep(1.0)
        assert len(ctl.commands) == n_before  # no command without a server
        pose_after_stop = ctl.pose
        assert ctl.base_speed() == 0.0  # the simulated base is at rest
        time.sleep(0.3)
        assert ctl.pose == pose_after_stop and len(ctl.commands) == n_before  # and stays there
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


class _HistoryLog(ScriptedBackend):
    """A scripted backend that keeps the history and the robot each request carried."""

    def infer_batch(self, observations, instructions, histories, robots=None):
        self.histories = getattr(self, "histories", []) + [h for h in histories]
        self.robots = getattr(self, "robots", []) + list(robots)
        return super().infer_batch(observations, instructions, histories, robots)


def test_requests_carry_the_history_in_the_training_data_form():
    """The runtime sends the last ``history_steps`` state-action pairs as the data engine writes
    them: step index, odometry pose, action, and the command as the motion it produced in the
    simulator (``move forward 20 cm`` at 0.8 m/s for a 0.25 s period), not the raw action."""
    from mobilevla.data.requests import _history  # the training data's history writer
    from mobilevla.trajectory import StepLabel
    from mobilevla.types import Pose2D

    backend = _HistoryLog([TaskAction(0.8, 0.0, 0.0)])
    with run_server_in_thread(backend, ServerConfig(port=0)) as h:
        ctl = make_controller("sim", robot="go2", end_on_stop=False)
        RobotRuntime(ctl, PolicyClient(h.url), "go", RuntimeConfig(control_rate_hz=0, max_steps=6, history_steps=3)).run()
    hs = backend.histories
    assert hs[0] is None and [len(x) for x in hs[1:]] == [1, 2, 3, 3, 3]
    last = hs[-1]
    assert [e["step"] for e in last] == [2, 3, 4]
    assert set(last[0]) == {"step", "pose", "action", "nav_action"} and last[0]["action"]["behavior"] == "locomotion"
    assert all(e["nav_action"].startswith("move forward") and e["nav_action"] != "move forward 25 cm" for e in last)
    assert last[1]["pose"][0] > last[0]["pose"][0]  # odometry poses, not zeros
    # the same keys and shapes as a training sample's history
    t = SimpleNamespace(steps=[StepLabel(k, Pose2D(*e["pose"]), TaskAction.from_dict(e["action"]), e["nav_action"]) for k, e in enumerate(last)])
    assert [set(x) for x in _history(t, 3, 3)] == [set(e) for e in last]


class _NamesItsSentence(_HistoryLog):
    """A scripted backend whose rationale names the instruction's sentence being carried out."""

    def infer_batch(self, observations, instructions, histories, robots=None):
        outs = super().infer_batch(observations, instructions, histories, robots)
        return [dataclasses.replace(o, reasoning="Now: walk past the sofa. So I walk forward.") for o in outs]


def test_the_sentence_a_reply_names_travels_in_the_next_requests_history():
    """The runtime keeps the sentence each reply's rationale named ("Now: ...") as its history
    entry's part, as the evaluation does (model.history_format=nav_step_part shows it)."""
    backend = _NamesItsSentence([TaskAction(0.8, 0.0, 0.0)])
    with run_server_in_thread(backend, ServerConfig(port=0)) as h:
        ctl = make_controller("sim", robot="go2", end_on_stop=False)
        RobotRuntime(ctl, PolicyClient(h.url), "go", RuntimeConfig(control_rate_hz=0, max_steps=3, history_steps=2)).run()
    said = "walk past the sofa."
    assert [[e["part"] for e in x] for x in backend.histories[1:]] == [[said], [said, said]]


class _FixedMetadata(ScriptedBackend):
    def __init__(self, limits=None, behaviors=None):
        super().__init__([TaskAction(0.2, 0.0, 0.0, "dance")], limits=limits)
        if behaviors is not None:
            self.behaviors = list(behaviors)


def test_limits_that_exclude_zero_are_refused_at_connect_time():
    from mobilevla.deploy.safety import UnsafeLimits

    bad = {"vx": [0.9, 1.5], "vy": [-0.3, 0.3], "omega": [-1.0, 1.0]}
    with run_server_in_thread(_FixedMetadata(limits=bad), ServerConfig(port=0)) as h:
        ctl = make_controller("sim", robot="go2")
        with pytest.raises(UnsafeLimits, match=r"action_limits: vx range \[0.9, 1.5\] excludes 0"):
            RobotRuntime(ctl, PolicyClient(h.url), "go", RuntimeConfig(control_rate_hz=0, max_steps=3)).run()
        assert ctl.commands == []  # not one command was sent


def test_behaviors_the_robot_lacks_become_stop_even_when_none_is_shared():
    with run_server_in_thread(_FixedMetadata(behaviors=["dance", "grasp", "moonwalk"]), ServerConfig(port=0)) as h:
        ctl = make_controller("sim", robot="go2")
        res = RobotRuntime(ctl, PolicyClient(h.url), "go", RuntimeConfig(control_rate_hz=0, max_steps=3)).run()
    assert res.steps == 3 and res.safety_counts == {"unsupported_behavior": 3}
    assert all(c == TaskAction(0.0, 0.0, 0.0, "locomotion") for c in ctl.commands)  # stood still, never danced


def test_robot_run_exits_non_zero_after_giving_up_and_reads_the_key_from_a_file(tmp_path):
    key_file = tmp_path / "key"
    key_file.write_text("s3cret\n")
    backend = ScriptedBackend([TaskAction(0.1, 0.0, 0.0)])
    h = run_server_in_thread(backend, ServerConfig(port=0), api_key="s3cret").__enter__()
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    env.pop("MOBILEVLA_API_KEY", None)
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from mobilevla.cli import main; sys.exit(main())", "robot",
                             "run", "--server", h.url, "--robot", "sim", "--instruction", "go", "--rate", "20",
                             "--api-key-file", str(key_file), "--give-up-after", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        for line in proc.stdout:  # served with the key from the file ...
            if line.startswith("step    2"):
                break
        h.stop(kill=True)  # ... then the server goes away for good
        out, err = proc.communicate(timeout=60)
    finally:
        h.stop()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, out + err
    assert "gave up: server unreachable" in err


def test_api_key_sources(tmp_path):
    from mobilevla.deploy.apikey import resolve_api_key

    f = tmp_path / "k"
    f.write_text("from-file\nignored\n")
    assert resolve_api_key(None, None, {}) is None
    assert resolve_api_key(None, None, {"MOBILEVLA_API_KEY": "from-env"}) == "from-env"
    assert resolve_api_key(None, None, {"MOBILEVLA_API_KEY_FILE": str(f)}) == "from-file"
    assert resolve_api_key("from-flag", None, {"MOBILEVLA_API_KEY": "from-env"}) == "from-flag"
    assert resolve_api_key("from-flag", str(f), {}) == "from-file"
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ValueError, match="first line is empty"):
        resolve_api_key(None, str(tmp_path / "empty"), {})
    with pytest.raises(ValueError, match="cannot read"):
        resolve_api_key(None, str(tmp_path / "missing"), {})


def test_requests_name_the_robot_and_the_policy_answers_with_its_behaviors(tiny_ckpt):
    """The sim Go2 and the sim G1 name themselves in every request; with the model's behavior
    head biased far toward grasp (a G1-only behavior) the server never sends the Go2 a grasp,
    and the G1 gets it."""
    import torch

    from mobilevla.sim.robots import ROBOTS

    log = _HistoryLog([TaskAction(0.2, 0.0, 0.0)])
    with run_server_in_thread(log, ServerConfig(port=0)) as h:
        for robot in ("go2", "g1"):
            rt = RobotRuntime(make_controller("sim", robot=robot, end_on_stop=False), PolicyClient(h.url), "go",
                              RuntimeConfig(control_rate_hz=0, max_steps=2))
            rt.run()
            assert rt.request_robot == robot
        with pytest.raises(ValueError, match=r"serves the robots \['g1', 'go2'\], not 'spot'"):
            RobotRuntime(make_controller("sim", robot="go2"), PolicyClient(h.url), "go", RuntimeConfig(max_steps=1),
                         robot="spot").run()
    assert log.robots == ["go2", "go2", "g1", "g1"]

    backend = MobileVLABackend.from_checkpoint(tiny_ckpt)
    with torch.no_grad():
        backend.policy.decoder.beh_head[-1].bias[backend.policy.vocab.index("grasp")] += 50.0
    raw = {}
    with run_server_in_thread(backend, ServerConfig(port=0)) as h:
        for robot in ("go2", "g1"):
            ctl = make_controller("sim", robot=robot, end_on_stop=False)
            res = RobotRuntime(ctl, PolicyClient(h.url), "pick up the ball", RuntimeConfig(control_rate_hz=0, max_steps=3)).run()
            raw[robot] = [r.raw.behavior for r in res.records]
    assert len(raw["go2"]) == 3 and set(raw["go2"]) <= set(ROBOTS["go2"].skills)  # what the server sent
    assert "grasp" in raw["g1"]
