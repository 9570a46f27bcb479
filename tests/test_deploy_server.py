"""The policy server on loopback with the real tiny MobileVLAPolicy: handshake, /healthz,
API key, batching across robots, each request's robot restricting the behaviors (also for
robots of different kinds in one batch), and faults (bad, oversized and truncated frames,
an unknown robot, a slow client) that must never take the server down or affect another
robot."""

import socket
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from mobilevla.deploy import protocol as P
from mobilevla.deploy.backends import MobileVLABackend, ScriptedBackend
from mobilevla.deploy.client import AuthError, ConnectionLost, PolicyClient, ServerError
from mobilevla.deploy.config import ServerConfig
from mobilevla.deploy.server import PolicyServer, ServerHandle, run_server_in_thread
from mobilevla.deploy.testing import build_tiny_checkpoint, observation_for
from mobilevla.sim.robots import ROBOTS
from mobilevla.types import TaskAction


@pytest.fixture(scope="module")
def backend(deploy_backend):
    return deploy_backend


@pytest.fixture(scope="module")
def server(backend):
    with run_server_in_thread(backend, ServerConfig(port=0, max_frame_bytes=2 * 1024 * 1024, batch_window_ms=20)) as h:
        yield h


def _client(server, **kw):
    c = PolicyClient(server.url, **kw)
    c.connect()
    return c


def test_metadata_handshake(server, backend):
    c = _client(server)
    m = c.metadata
    cfg = backend.policy.cfg
    assert m["protocol_version"] == P.PROTOCOL_VERSION and m["protocol"] == "mobilevla-policy"
    assert m["behaviors"] == list(cfg.behaviors)
    assert m["observation_spec"]["rgb"]["shape"] == [cfg.model.rgb_frames, cfg.model.image_size, cfg.model.image_size, 3]
    assert m["observation_spec"]["points"]["shape"] == [cfg.model.num_points, cfg.model.point_channels]
    assert set(m["action_limits"]) == {"vx", "vy", "omega"} and m["control_rate_hz"] == 4.0
    assert m["model_id"] == "tiny" and m["max_frame_bytes"] == 2 * 1024 * 1024
    assert m["robots"] == ["g1", "go2"]  # the values a request's robot may take
    c.close()


def test_healthz_over_http(server):
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as r:
        assert r.status == 200 and r.read() == b"ok\n"


def test_infer_returns_action_reasoning_and_timing(server, backend):
    c = _client(server)
    obs = observation_for(c.metadata, seed=1)
    r = c.infer(obs, "walk forward to the door")

    direct = backend.policy.act(P.wire_to_observation(obs), "walk forward to the door")
    assert r.action.behavior in c.metadata["behaviors"]
    assert r.action == direct.action  # the server is the same deterministic model
    assert r.reasoning == direct.reasoning and isinstance(r.answer, str)
    assert {"decode_request", "queue", "inference", "action_decoding", "server_total", "batch_size"} <= set(r.server_timing_ms)
    assert {"serialise", "rtt", "deserialise"} == set(r.client_timing_ms)
    assert r.server_timing_ms["server_total"] <= r.client_timing_ms["rtt"]
    assert c.ping() > 0
    c.close()


def test_requests_from_several_robots_are_batched(server):
    clients = [_client(server) for _ in range(4)]
    obs = [observation_for(c.metadata, seed=i) for i, c in enumerate(clients)]
    before = server.server.stats["batches"], server.server.stats["requests"]
    barrier = threading.Barrier(4)
    results, errors = [None] * 4, []

    def robot(i):
        try:
            barrier.wait(5)
            results[i] = [clients[i].infer(obs[i], "go to the kitchen") for _ in range(3)]
        except Exception as e:  # surfaced below
            errors.append(e)

    ts = [threading.Thread(target=robot, args=(i,)) for i in range(4)]
    [t.start() for t in ts]
    [t.join(60) for t in ts]
    assert not errors and all(r is not None for r in results)
    batches = server.server.stats["batches"] - before[0]
    requests = server.server.stats["requests"] - before[1]
    assert requests == 12 and batches < 12  # at least one act_batch answered several robots
    assert max(x.server_timing_ms["batch_size"] for r in results for x in r) > 1
    for c in clients:
        c.close()


BAD_FRAMES = {
    "garbage": b"\xc1\x00\xff garbage",
    "truncated": None,  # filled in from a real request
    "not_a_map": P.packb([1, 2, 3]),
    "unknown_type": P.packb({"type": "fly", "v": 1, "id": 1}),
    "bad_version": P.packb({"type": "infer", "v": 42, "id": 1}),
    "no_instruction": None,
    "wrong_shape": None,
    "wrong_dtype": None,
    "nan_points": None,
}


def _bad_frames(meta):
    good = observation_for(meta)
    frames = {k: v for k, v in BAD_FRAMES.items() if v is not None}
    full = P.packb(P.make_infer(7, good, "go"))
    frames["truncated"] = full[: len(full) // 2]
    frames["no_instruction"] = P.packb({"type": "infer", "v": 1, "id": 7, "observation": good})
    frames["wrong_shape"] = P.packb(P.make_infer(7, {**good, "rgb": good["rgb"][:, :5]}, "go"))
    frames["wrong_dtype"] = P.packb(P.make_infer(7, {**good, "rgb": good["rgb"].astype(np.float32)}, "go"))
    frames["nan_points"] = P.packb(P.make_infer(7, {**good, "points": np.full_like(good["points"], np.nan)}, "go"))
    import msgpack

    frames["object_array"] = msgpack.packb({"type": "infer", "v": 1, "id": 7, "instruction": "go", "observation": {
        "rgb": {"__ndarray__": True, "data": b"\0" * 8, "dtype": "|O", "shape": [1]}}}, use_bin_type=True)
    return frames


def test_bad_frames_get_error_replies_and_nobody_else_notices(server):
    c, other = _client(server), _client(server)
    good = observation_for(c.metadata)
    expect = {"garbage": P.ERR_BAD_FRAME, "truncated": P.ERR_BAD_FRAME, "not_a_map": P.ERR_BAD_REQUEST,
              "unknown_type": P.ERR_BAD_REQUEST, "bad_version": P.ERR_VERSION, "no_instruction": P.ERR_BAD_REQUEST,
              "wrong_shape": P.ERR_BAD_OBSERVATION, "wrong_dtype": P.ERR_BAD_OBSERVATION,
              "nan_points": P.ERR_BAD_OBSERVATION, "object_array": P.ERR_BAD_FRAME}
    for name, frame in _bad_frames(c.metadata).items():
        reply = c.send_raw(frame)
        assert reply["type"] == "error" and reply["code"] == expect[name], (name, reply)
        assert other.infer(good, "go").action is not None  # the other robot is served meanwhile
    assert c.send_raw("a text frame")["code"] == P.ERR_TEXT_FRAME
    assert c.infer(good, "go").action is not None  # and the faulty connection is still usable
    with pytest.raises(ServerError) as e:
        c.infer({**good, "rgb": good["rgb"][:1]}, "go")
    assert e.value.code == P.ERR_BAD_OBSERVATION
    c.close()
    other.close()


def test_oversized_frame_closes_only_that_connection(server):
    from websockets.exceptions import ConnectionClosed

    c, other = _client(server), _client(server)
    good = observation_for(c.metadata)
    with pytest.raises(ConnectionClosed) as e:
        c.send_raw(P.packb({"type": "infer", "v": 1, "id": 1, "blob": b"\0" * (3 * 1024 * 1024)}))
    assert e.value.rcvd is not None and e.value.rcvd.code == 1009  # "message too big"
    assert other.infer(good, "go").action is not None
    assert _client(server).infer(good, "go").action is not None  # new robots still welcome
    other.close()


def test_slow_clients_do_not_block_others(server):
    # one that opens TCP and stalls in the middle of the HTTP upgrade ...
    stalled = socket.create_connection(("127.0.0.1", server.port), timeout=5)
    stalled.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")
    # ... and one that sends requests but never reads the replies
    lazy = _client(server)
    obs = observation_for(lazy.metadata)
    frame = P.packb(P.make_infer(1, obs, "go"))
    for _ in range(5):
        lazy._ws.send(frame)
    c = _client(server)
    for _ in range(3):
        assert c.infer(obs, "go").action is not None
    c.close()
    lazy.close()
    stalled.close()


def test_api_key(backend):
    with run_server_in_thread(backend, ServerConfig(port=0), api_key="s3cret") as h:
        with pytest.raises(AuthError):
            PolicyClient(h.url).connect()
        with pytest.raises(AuthError):
            PolicyClient(h.url, api_key="wrong").connect()
        # /healthz stays open for load balancers
        with urllib.request.urlopen(f"http://127.0.0.1:{h.port}/healthz", timeout=5) as r:
            assert r.status == 200
        ok = PolicyClient(h.url, api_key="s3cret")
        meta = ok.connect()
        assert ok.infer(observation_for(meta), "go").action is not None
        ok.close()


# ------------------------------------------------------------------ the request's robot
G1_ONLY = set(ROBOTS["g1"].skills) - set(ROBOTS["go2"].skills)  # reach, grasp, lift, transport, place


@pytest.fixture(scope="module")
def grasping(tmp_path_factory):
    """The tiny model with its behavior head's bias pushed far toward grasp (a G1-only
    behavior): unrestricted, it grasps on every observation."""
    import torch

    b = MobileVLABackend.from_checkpoint(str(build_tiny_checkpoint(tmp_path_factory.mktemp("grasping") / "tiny")))
    with torch.no_grad():
        b.policy.decoder.beh_head[-1].bias[b.policy.vocab.index("grasp")] += 50.0
    return b


def test_a_go2_request_never_gets_a_g1_behavior_and_a_g1_request_can(grasping):
    assert "grasp" in G1_ONLY
    with run_server_in_thread(grasping, ServerConfig(port=0)) as h:
        c = _client(h)
        for seed in range(4):
            obs = observation_for(c.metadata, seed=seed)
            assert c.infer(obs, "pick up the ball").action.behavior == "grasp"  # no robot: unrestricted
            assert c.infer(obs, "pick up the ball", robot="g1").action.behavior == "grasp"
            go2 = c.infer(obs, "pick up the ball", robot="go2")
            assert go2.action.behavior in ROBOTS["go2"].skills
            assert all(go2.behavior_probs[b] == 0.0 for b in G1_ONLY)
            assert sum(go2.behavior_probs.values()) == pytest.approx(1.0, abs=1e-5)
        # the reply names the robot it was answered for
        assert c.send_raw(P.packb(P.make_infer(5, obs, "go", robot="go2")))["robot"] == "go2"
        assert c.send_raw(P.packb(P.make_infer(6, obs, "go")))["robot"] is None
        # an openpi request: unrestricted without a robot, restricted with one
        openpi_obs = {"observation/image": obs["rgb"][-1], "prompt": "pick up the ball"}
        assert c.send_raw(P.packb(openpi_obs))["behavior"] == "grasp"
        assert c.send_raw(P.packb({**openpi_obs, "robot": "go2"}))["behavior"] in ROBOTS["go2"].skills
        c.close()


def test_an_unknown_robot_gets_an_error_naming_the_field_and_the_connection_serves_on(grasping):
    with run_server_in_thread(grasping, ServerConfig(port=0)) as h:
        c = _client(h)
        obs = observation_for(c.metadata)
        before = h.server.stats["requests"]
        with pytest.raises(ServerError) as e:
            c.infer(obs, "go", robot="spot")
        assert e.value.code == P.ERR_BAD_REQUEST and "'robot'" in e.value.message and "'spot'" in e.value.message
        assert "['g1', 'go2']" in e.value.message
        for bad in (5, b"go2", ["go2"], "GO2", ""):
            reply = c.send_raw(P.packb({**P.make_infer(8, obs, "go"), "robot": bad}))
            assert reply["type"] == "error" and reply["code"] == P.ERR_BAD_REQUEST and "'robot'" in reply["message"], bad
        assert h.server.stats["requests"] == before  # refused before it was queued
        assert c.infer(obs, "go", robot="go2").action.behavior in ROBOTS["go2"].skills  # the same connection answers
        c.close()


def test_robots_of_different_kinds_in_one_batch_each_get_their_own_behaviors(grasping):
    # a long window: the batcher waits until both connected robots have a request in
    with run_server_in_thread(grasping, ServerConfig(port=0, batch_window_ms=5000)) as h:
        go2, g1 = _client(h), _client(h)
        obs = observation_for(go2.metadata, seed=2)
        before = h.server.stats["batches"]
        go2._ws.send(P.packb(P.make_infer(1, obs, "pick up the ball", robot="go2")))
        g1._ws.send(P.packb(P.make_infer(2, obs, "pick up the ball", robot="g1")))
        r_go2, r_g1 = (P.unpackb(c._ws.recv(timeout=60)) for c in (go2, g1))
        assert h.server.stats["batches"] - before == 1  # one act_batch call answered both
        assert r_go2["timing_ms"]["batch_size"] == r_g1["timing_ms"]["batch_size"] == 2
        assert (r_go2["robot"], r_g1["robot"]) == ("go2", "g1")
        assert r_go2["action"]["behavior"] in ROBOTS["go2"].skills
        assert all(r_go2["behavior_probs"][b] == 0.0 for b in G1_ONLY)
        assert r_g1["action"]["behavior"] == "grasp"
        go2.close()
        g1.close()


class _HeldBackend(ScriptedBackend):
    """A scripted backend whose inference waits until the test lets it go."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.entered, self.release = threading.Event(), threading.Event()

    def infer_batch(self, *a, **kw):
        self.entered.set()
        self.release.wait(10)
        return super().infer_batch(*a, **kw)


def test_stop_with_a_request_in_flight_shuts_the_server_down():
    """Stopping while a request is being inferred: the batcher answers it before the server
    closes its connections, so the server thread ends instead of waiting on that reply forever."""
    backend = _HeldBackend([TaskAction(0.4, 0.0, 0.0)])
    handle = ServerHandle(PolicyServer(backend, ServerConfig(port=0))).start()
    c = PolicyClient(handle.url, request_timeout_s=20)
    c.connect()
    obs = observation_for(c.metadata)
    errors = []

    def request():
        try:
            c.infer(obs, "go")
        except Exception as e:  # the server may close before or after sending the reply
            errors.append(e)

    req = threading.Thread(target=request)
    req.start()
    assert backend.entered.wait(10)  # the request is inside the backend
    stopper = threading.Thread(target=handle.stop)
    stopper.start()
    time.sleep(0.2)  # the stop is under way while the request is still held
    backend.release.set()
    stopper.join(15)
    req.join(15)
    assert not handle._thread.is_alive()  # the server thread ended
    assert not stopper.is_alive() and not req.is_alive()
    assert all(isinstance(e, ConnectionLost) for e in errors), errors  # a reply, or the closed connection
    c.close()
