"""Wire protocol: numpy over msgpack without pickle; every bad frame is a ProtocolError."""

import msgpack
import numpy as np
import pytest

from mobilevla.deploy import protocol as P
from mobilevla.types import CameraIntrinsics, Observation, Pose2D


@pytest.mark.parametrize("dtype", ["uint8", "int16", "int64", "float16", "float32", "float64", "bool"])
def test_array_roundtrip_keeps_dtype_shape_values(dtype):
    a = (np.arange(24).reshape(2, 3, 4) % 7).astype(dtype)
    b = P.unpackb(P.packb({"a": a, "nested": [a[0]]}))
    assert b["a"].dtype == a.dtype and b["a"].shape == a.shape
    np.testing.assert_array_equal(b["a"], a)
    np.testing.assert_array_equal(b["nested"][0], a[0])
    b["a"][...] = 0  # decoded arrays are writable copies, not views on the frame


def test_non_contiguous_and_scalars():
    a = np.arange(20, dtype=np.float32).reshape(4, 5)[:, ::2]
    out = P.unpackb(P.packb({"a": a, "s": np.float32(1.5), "t": (1, 2)}))
    np.testing.assert_array_equal(out["a"], a)
    assert out["s"] == 1.5 and out["t"] == [1, 2]


def test_object_arrays_cannot_be_sent():
    with pytest.raises(TypeError, match="dtype"):
        P.packb({"a": np.array([object()], dtype=object)})
    with pytest.raises(TypeError):
        P.packb({"x": {1, 2}.__iter__()})


def _raw(d):
    return msgpack.packb(d, use_bin_type=True)


@pytest.mark.parametrize(
    "frame, match",
    [
        (_raw({"__ndarray__": True, "data": b"\0" * 8, "dtype": "|O", "shape": [1]}), "not allowed"),
        (_raw({"__ndarray__": True, "data": b"\0" * 8, "dtype": "<U2", "shape": [1]}), "not allowed"),
        (_raw({"__ndarray__": True, "data": b"\0" * 7, "dtype": "<f4", "shape": [2]}), "needs 8 bytes"),
        (_raw({"__ndarray__": True, "data": "text", "dtype": "<f4", "shape": [1]}), "bin"),
        (_raw({"__ndarray__": True, "dtype": "<f4", "shape": [1]}), "malformed"),
        (_raw({"__ndarray__": True, "data": b"", "dtype": "<f4", "shape": [-1]}), "shape"),
        (b"\xc1\xc1\xc1", "msgpack"),
        (_raw({"a": 1}) + b"\x01", "trailing"),
        (msgpack.packb(msgpack.ExtType(1, b"x")), "msgpack"),
    ],
)
def test_bad_frames_raise_protocol_error(frame, match):
    with pytest.raises(P.ProtocolError, match=match) as e:
        P.unpackb(frame)
    assert e.value.code == P.ERR_BAD_FRAME


def test_truncated_frame_at_every_cut_point_is_a_protocol_error():
    frame = P.packb(P.make_infer(1, {"rgb": np.zeros((1, 4, 4, 3), np.uint8)}, "go"))
    for cut in range(1, len(frame), 7):
        with pytest.raises(P.ProtocolError):
            P.unpackb(frame[:cut])


def test_text_frame_and_size_limit():
    with pytest.raises(P.ProtocolError) as e:
        P.unpackb("hello")
    assert e.value.code == P.ERR_TEXT_FRAME
    with pytest.raises(P.ProtocolError, match="exceeds"):
        P.unpackb(b"\x00" * 100, max_bytes=10)


def test_envelope_checks():
    assert P.check_message({"type": "infer", "v": P.PROTOCOL_VERSION, "id": 3})["id"] == 3
    with pytest.raises(P.ProtocolError) as e:
        P.check_message({"type": "infer", "v": 99})
    assert e.value.code == P.ERR_VERSION
    for bad in ([1, 2], {"v": 1}, {"type": "infer", "id": "x"}, {"type": "infer", "id": True}):
        with pytest.raises(P.ProtocolError):
            P.check_message(bad)


SPEC = {
    "rgb": {"dtype": "uint8", "shape": [2, 8, 8, 3], "required": True},
    "points": {"dtype": "float32", "shape": [None, 3], "required": False},
}


def test_observation_spec_checks_name_the_key():
    ok = {"rgb": np.zeros((2, 8, 8, 3), np.uint8), "points": np.zeros((5, 3), np.float32)}
    assert P.check_observation(ok, SPEC) is ok
    cases = [
        ({}, "rgb is missing"),
        ({"rgb": np.zeros((2, 8, 8, 3), np.float32)}, "must be uint8"),
        ({"rgb": np.zeros((1, 8, 8, 3), np.uint8)}, "shape"),
        ({"rgb": ok["rgb"], "points": np.full((5, 3), np.nan, np.float32)}, "NaN"),
        ({"rgb": ok["rgb"], "pose": [1, 2]}, "pose"),
        ({"rgb": ok["rgb"], "intrinsics": {"fx": 1}}, "intrinsics"),
        ({"rgb": [1, 2]}, "array"),
    ]
    for wire, match in cases:
        with pytest.raises(P.ProtocolError, match=match) as e:
            P.check_observation(wire, SPEC)
        assert e.value.code == P.ERR_BAD_OBSERVATION


def test_observation_to_wire_and_back():
    K = CameraIntrinsics.from_fov(8, 8, 60)
    obs = Observation(rgb=np.ones((2, 8, 8, 3), np.uint8), depth=np.ones((2, 8, 8), np.float32),
                      points=np.zeros((4, 3), np.float32), intrinsics=K, pose=Pose2D(1.0, 2.0, 0.5), timestamp=3.0)
    back = P.wire_to_observation(P.unpackb(P.packb(P.observation_to_wire(obs))))
    assert back.intrinsics == K and back.pose == Pose2D(1.0, 2.0, 0.5) and back.timestamp == 3.0
    np.testing.assert_array_equal(back.depth, obs.depth)
