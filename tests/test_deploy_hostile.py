"""Hostile input to the policy server on loopback: a fuzz run of generated bad frames, the
malformed frames that used to close the connection, extension types and non-integer
versions, absurd intrinsics and points, and oversized requests that must never become work
for the model thread that every robot shares."""

import math

import msgpack
import numpy as np
import pytest
from websockets.sync.client import connect

from mobilevla.deploy import protocol as P
from mobilevla.deploy.backends import MobileVLABackend, ScriptedBackend
from mobilevla.deploy.config import ServerConfig
from mobilevla.deploy.limits import truncate_request
from mobilevla.deploy.server import run_server_in_thread
from mobilevla.deploy.testing import observation_for
from mobilevla.types import TaskAction

FRAME_LIMIT = 2 * 1024 * 1024


@pytest.fixture(scope="module")
def backend(deploy_backend):
    return deploy_backend


@pytest.fixture(scope="module")
def server(backend):
    with run_server_in_thread(backend, ServerConfig(port=0, max_frame_bytes=FRAME_LIMIT)) as h:
        yield h


class Raw:
    """A bare websocket: sends any frame, returns the reply as ('map', dict) or ('text', str)."""

    def __init__(self, url):
        self.ws = connect(url, max_size=None, compression=None)
        self.metadata = P.unpackb(self.ws.recv(timeout=10))

    def send(self, frame):
        self.ws.send(frame)
        return self.recv()

    def recv(self):
        r = self.ws.recv(timeout=30)
        return ("text", r) if isinstance(r, str) else ("map", P.unpackb(r))

    def close(self):
        self.ws.close()


def _infer(obs, instruction="go", **extra):
    return {"type": "infer", "v": 1, "id": 7, "instruction": instruction, "observation": obs, **extra}


def _pack(msg):
    return msgpack.packb(msg, default=P._encode_default, use_bin_type=True)


def _is_error(kind, reply, openpi_mode=False):
    if openpi_mode:
        return kind == "text" and reply.split(":", 1)[0] in (P.ERR_BAD_REQUEST, P.ERR_BAD_OBSERVATION, P.ERR_BAD_FRAME)
    return kind == "map" and reply.get("type") == "error" and isinstance(reply.get("message"), str)


# ------------------------------------------------------------------ the frames that used to close the connection
def test_frames_that_closed_the_connection_now_get_error_replies(server):
    c = Raw(server.url)
    good = observation_for(c.metadata)
    intr = {"fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 32.0, "width": 64, "height": 64}
    cases = {
        "width inf": (_infer({**good, "intrinsics": {**intr, "width": math.inf}}), P.ERR_BAD_OBSERVATION),
        "height inf": (_infer({**good, "intrinsics": {**intr, "height": math.inf}}), P.ERR_BAD_OBSERVATION),
        "v multi-element array": ({**_infer(good), "v": np.array([1, 1])}, P.ERR_VERSION),
        "points_frame array": (_infer({**good, "points_frame": np.array([1, 2])}), P.ERR_BAD_OBSERVATION),
        "v true": ({**_infer(good), "v": True}, P.ERR_VERSION),
        "v 1.0": ({**_infer(good), "v": 1.0}, P.ERR_VERSION),
        "v [1]": ({**_infer(good), "v": [1]}, P.ERR_VERSION),
        "v array [1]": ({**_infer(good), "v": np.array([1])}, P.ERR_VERSION),
        "points 3e38": (_infer({**good, "points": np.full_like(good["points"], 3e38)}), P.ERR_BAD_OBSERVATION),
        "points -3e38": (_infer({**good, "points": np.full_like(good["points"], -3e38)}), P.ERR_BAD_OBSERVATION),
        "fx zero": (_infer({**good, "intrinsics": {**intr, "fx": 0.0}}), P.ERR_BAD_OBSERVATION),
        "cx 1e300": (_infer({**good, "intrinsics": {**intr, "cx": 1e300}}), P.ERR_BAD_OBSERVATION),
        "width 640.5": (_infer({**good, "intrinsics": {**intr, "width": 640.5}}), P.ERR_BAD_OBSERVATION),
    }
    for name, (msg, code) in cases.items():
        kind, reply = c.send(_pack(msg))
        assert kind == "map" and reply["type"] == "error" and reply["code"] == code, (name, reply)
    for name, ext in {"timestamp": msgpack.Timestamp(1, 0), "ext 5": msgpack.ExtType(5, b"x")}.items():
        frame = msgpack.packb({**_infer(good), "episode_id": ext}, default=P._encode_default, use_bin_type=True)
        kind, reply = c.send(frame)
        assert kind == "map" and reply["code"] == P.ERR_BAD_FRAME and "extension" in reply["message"], (name, reply)
    # long lists and maps are refused while decoding (they would be slow to walk on the event loop)
    for big in ({**_infer(good), "history": list(range(100_000))}, {**_infer(good), "x": {str(i): i for i in range(5000)}}):
        kind, reply = c.send(P.packb(big))
        assert kind == "map" and reply["code"] == P.ERR_BAD_FRAME, reply
    # the connection was kept through all of them
    kind, reply = c.send(P.packb(_infer(good)))
    assert kind == "map" and reply["type"] == "action"
    c.close()


# ------------------------------------------------------------------ the fuzz run
def _hostile_frames(meta, rng, n):
    """``n`` frames that are all bad, each with whether it is an openpi-mode frame (or None: either)."""
    good = observation_for(meta)
    intr = {"fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 32.0, "width": 64, "height": 64}
    valid = P.packb(_infer(good))
    bad_values = [True, False, 1.5, math.nan, math.inf, -math.inf, "x", "", b"bin", [1], [1, 2], {}, {"a": 1},
                  np.array([1, 2]), np.array([1.0]), np.zeros((2, 2), np.float32), -1, 2**63, None, 3e38,
                  msgpack.ExtType(3, b"\0"), msgpack.Timestamp(5, 0)]
    top_bad = {
        "v": [x for x in bad_values if not (type(x) is int and x == 1)],
        "id": [x for x in bad_values if not (type(x) is int) and x is not None],
        "type": [x for x in bad_values if x is not None] + ["fly", "INFER", "ping "],
        "instruction": [x for x in bad_values if not (isinstance(x, str) and x.strip())] + ["  ", "y" * 4097],
        "history": ["a", 5, {"a": 1}, [1], [None], ["x"], [{"step": 1}] * 33, [{"blob": "z" * 5000}], np.array([1.0]),
                    [msgpack.ExtType(1, b"")], True],
        "observation": [None, [], "x", {}, 5, {"rgb": None}, np.zeros(3, np.uint8)],
        "robot": [x for x in bad_values if x is not None] + ["spot", "GO2", "go2 ", "g1\0"],
    }
    obs_bad = {
        "rgb": [good["rgb"].astype(np.float32), good["rgb"][:, :5], good["rgb"][0], "img", [1, 2], np.array(5, np.uint8), None],
        "depth": [np.full_like(good["depth"], np.nan), np.full_like(good["depth"], np.inf), np.full_like(good["depth"], -1.0),
                  np.full_like(good["depth"], 3e38), good["depth"][:, :3], good["depth"].astype(np.int32)],
        "points": [np.full_like(good["points"], np.nan), np.full_like(good["points"], 3e38), np.full_like(good["points"], -3e38),
                   good["points"][:, :2], good["points"].astype(np.float64), good["points"] > 0],
        "points_frame": [np.array([1, 2]), 5, "sky", None, ["robot"], True],
        "pose": [[math.nan, 0, 0], [1e300, 0, 0], [0, 0], "0,0,0", [True, 0, 0], np.zeros(3)],
        "timestamp": ["now", math.nan, math.inf, [1], True, None],
        "intrinsics": [[1, 2], "K", {**intr, "fx": "50"}, {k: v for k, v in intr.items() if k != "cy"}]
        + [{**intr, k: v} for k in intr for v in (math.inf, -math.inf, math.nan, -5, 1e300, [1, 2], np.array([1.0, 2.0]), True)]
        + [{**intr, "width": 0}, {**intr, "height": 10**6}, {**intr, "width": 64.5}],
    }
    arrays = [
        {"__ndarray__": True, "data": b"\0" * 8, "dtype": d, "shape": [1]} for d in ("|O", "<U2", "|V8", "|S8", "M8[s]", 5, None)
    ] + [
        {"__ndarray__": True, "data": b"\0" * 4, "dtype": "<f4", "shape": s} for s in ([-1], [2], [2**62, 2**62], "1", [1.0], [True], None)
    ] + [
        {"__ndarray__": True, "data": "text", "dtype": "<f4", "shape": [1]},
        {"__ndarray__": True, "dtype": "<f4", "shape": [1]},
        {b"__ndarray__": True, b"data": b"\0" * 4, b"dtype": "|O", b"shape": [1]},
        {"__ndarray__": True, b"__ndarray__": True, "data": b"\0" * 4, "dtype": "<f4", "shape": [1]},
        {"__npgeneric__": True, "data": "x", "dtype": "<f4"},
        {"__npgeneric__": True, "data": 1, "dtype": "|O"},
        {"__npgeneric__": True, "data": 10**6, "dtype": "|i1"},
    ]
    openpi_bad = [
        {}, {"prompt": "go"}, {"observation/image": good["rgb"][0]},  # no prompt
        {"observation/image": good["rgb"][0].astype(np.float32), "prompt": "go"},
        {"observation/image": np.zeros((1, 1, 2, 2, 3), np.uint8), "prompt": "go"},
        {"observation/image": np.zeros((0, 4, 3), np.uint8), "prompt": "go"},
        {"observation/image": good["rgb"][0], "prompt": "p" * 5000},
        {"observation/image": good["rgb"][0], "prompt": 5},
        {"observation/image": good["rgb"][0], "observation/depth": np.full((8, 8), np.nan, np.float32), "prompt": "go"},
        {"observation/image": good["rgb"][0], "observation/points": np.full((8, 3), 3e38, np.float32), "prompt": "go"},
        {"images": {"cam": "x"}, "prompt": "go"}, {"images": [], "prompt": "go"},
        {"observation/image": good["rgb"][0], "prompt": "go", "history": "h" * 10},
        {"observation/image": good["rgb"][0], "prompt": "go", "robot": "spot"},
        {"observation/image": good["rgb"][0], "prompt": "go", "robot": 2},
    ]

    def frame_for(kind):
        if kind == 0:  # random bytes
            return bytes(rng.integers(0, 256, int(rng.integers(0, 48)), dtype=np.uint8)), None
        if kind == 1:  # truncated
            return valid[: int(rng.integers(0, len(valid)))], False
        if kind == 2:  # trailing bytes
            return valid + bytes(rng.integers(0, 256, int(rng.integers(1, 8)), dtype=np.uint8)), False
        if kind == 3:  # a bad top-level field
            key = list(top_bad)[int(rng.integers(len(top_bad)))]
            vals = top_bad[key]
            return _pack({**_infer(good), key: vals[int(rng.integers(len(vals)))]}), False
        if kind == 4:  # a bad observation field
            key = list(obs_bad)[int(rng.integers(len(obs_bad)))]
            vals = obs_bad[key]
            return _pack(_infer({**good, key: vals[int(rng.integers(len(vals)))]})), False
        if kind == 5:  # a malformed array where an array belongs
            key = ("rgb", "depth", "points")[int(rng.integers(3))]
            return _pack(_infer({**good, key: arrays[int(rng.integers(len(arrays)))]})), False
        if kind == 6:  # openpi mode, bad
            return P.packb(openpi_bad[int(rng.integers(len(openpi_bad)))]), True
        if kind == 7:  # not a map, or keys that are not strings
            return _pack([1, {"type": "infer"}, "x", None, {1: 2}, 3.5][int(rng.integers(6))]), False
        if kind == 8:  # a flipped byte inside a valid frame's header and envelope
            b = bytearray(valid)
            i = int(rng.integers(0, 40))
            b[i] ^= 1 << int(rng.integers(8))
            return bytes(b), None
        # deep nesting
        depth = int(rng.integers(200, 3000))
        return b"\x91" * depth + b"\xc0", False

    out = []
    for _ in range(n):
        frame, mode = frame_for(int(rng.integers(10)))
        if mode is None or frame != valid:
            out.append((frame, mode))
    return out


@pytest.mark.timeout(180)
def test_fuzz_every_hostile_frame_gets_an_error_reply(server, backend):
    c = Raw(server.url)
    rng = np.random.default_rng(1234)
    frames = _hostile_frames(c.metadata, rng, 1300)
    assert len(frames) >= 1000
    before = dict(server.server.stats)
    served = 0
    for i, (frame, openpi_mode) in enumerate(frames):
        kind, reply = c.send(frame)
        if openpi_mode is None:  # random bytes / a flipped bit: an error of either form, or (rarely) still valid
            if kind == "map" and reply.get("type") in ("action", "pong", "reset"):
                served += 1
                continue
            assert _is_error(kind, reply) or _is_error(kind, reply, openpi_mode=True), (i, frame[:80], reply)
        else:
            assert _is_error(kind, reply, openpi_mode), (i, frame[:80], reply)
    # nothing hostile reached the model (beyond a flipped bit that left a valid request)
    assert server.server.stats["requests"] - before["requests"] == served
    # a valid request is still served correctly on the same connection
    good = observation_for(c.metadata, seed=3)
    kind, reply = c.send(P.packb(_infer(good, "walk forward to the door")))
    direct = backend.policy.act(P.wire_to_observation(good), "walk forward to the door")
    assert kind == "map" and reply["type"] == "action"
    assert TaskAction.from_dict(reply["action"]) == direct.action and reply["reasoning"] == direct.reasoning
    c.close()


# ------------------------------------------------------------------ bounded work per request
def test_limits_are_advertised_and_checked_before_queueing(server):
    c = Raw(server.url)
    lim = c.metadata["limits"]
    assert lim == {"max_instruction_chars": 4096, "max_history_entries": 32, "max_history_entry_bytes": 4096}
    good = observation_for(c.metadata)
    before = server.server.stats["requests"]
    for msg, word in [
        (_infer(good, "x" * 4097), "instruction"),
        (_infer(good, history=[{"step": i} for i in range(33)]), "history"),
        (_infer(good, history=[{"nav_action": "y" * 5000}]), "history[0]"),
        (_infer(good, history=["not a map"]), "history[0]"),
    ]:
        kind, reply = c.send(P.packb(msg))
        assert kind == "map" and reply["code"] == P.ERR_BAD_REQUEST and word in reply["message"], reply
    assert server.server.stats["requests"] == before  # none of them was queued
    kind, reply = c.send(P.packb(_infer(good, "x" * 4096, history=[{"step": i} for i in range(32)])))
    # at the limits the request is queued; the tiny model's own max_seq_len (512 tokens) may still refuse it
    assert server.server.stats["requests"] == before + 1
    assert reply["type"] == "action" or (reply["code"] == P.ERR_INFERENCE and "max_seq_len" in reply["message"]), reply
    kind, reply = c.send(P.packb(_infer(good, "go to the door", history=[{"step": i} for i in range(32)])))
    assert reply["type"] == "action"
    c.close()


def test_an_oversized_request_does_not_delay_another_robot_by_more_than_one_batch():
    backend = ScriptedBackend([TaskAction(0.3, 0.0, 0.1)])
    with run_server_in_thread(backend, ServerConfig(port=0, max_frame_bytes=FRAME_LIMIT, batch_window_ms=50)) as h:
        a, b = Raw(h.url), Raw(h.url)
        good = observation_for(a.metadata)
        huge_history = _infer(good, history=[{"nav_action": "h" * (FRAME_LIMIT - 300_000)}])
        huge_instruction = _infer(good, "i" * (FRAME_LIMIT - 300_000))
        for oversized in (huge_history, huge_instruction):
            backend.calls.clear()
            a.ws.send(P.packb(oversized))  # robot A first, robot B right behind it
            b.ws.send(P.packb(_infer(good, "walk to the door")))
            kind_a, reply_a = a.recv()
            kind_b, reply_b = b.recv()
            assert reply_a["type"] == "error" and reply_a["code"] == P.ERR_BAD_REQUEST
            assert reply_b["type"] == "action" and reply_b["action"]["velocity"] == [0.3, 0.0, 0.1]
            # B was answered by the first batch the model ran, which held B alone: A's request
            # never became work for the model thread
            assert backend.calls == [1] and reply_b["timing_ms"]["batch_size"] == 1
        a.close()
        b.close()


def test_the_backend_truncates_before_tokenising(backend):
    bounded = MobileVLABackend(backend.policy, max_instruction_chars=200, max_history_entries=8)
    meta = bounded.metadata()
    obs = P.wire_to_observation(observation_for({"observation_spec": meta["observation_spec"]}, seed=5))
    long_history = [{"step": i, "action": {"velocity": [0.1, 0.0, 0.0], "behavior": "locomotion"}} for i in range(200)]
    instruction = "walk forward to the door " * 400  # 10000 characters
    got = bounded.infer_batch([obs], [instruction], [long_history])[0]
    ins, hist = truncate_request(instruction, long_history, 200, 8)
    assert len(ins) == 200 and hist == long_history[-8:]
    want = backend.policy.act(obs, ins, hist)
    assert got.action == want.action and got.reasoning == want.reasoning
