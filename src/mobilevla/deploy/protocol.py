"""The policy server's wire protocol: msgpack frames carrying numpy arrays, never pickle.

Written down (and versioned) in ``docs/protocol.md``. Only numpy, msgpack and the standard
library are imported here, so the robot side can use this module without torch or mujoco.

An array travels as a msgpack map ``{"__ndarray__": True, "data": <bin>, "dtype": "<f4",
"shape": [..]}``. The keys may also be msgpack bin (``b"__ndarray__"``, what openpi's
msgpack-numpy writes), and a numpy scalar may come as openpi's ``{b"__npgeneric__": True,
b"data": x, b"dtype": "<f4"}``. Only plain numeric dtypes are accepted on decode (bool, ints,
uints, floats); object, string, void and structured dtypes and msgpack extension types
(Timestamp included) are refused, so a frame can never make the decoder build arbitrary
Python objects.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
PROTOCOL_NAME = "mobilevla-policy"

# message types
MSG_METADATA = "metadata"
MSG_INFER = "infer"
MSG_ACTION = "action"
MSG_ERROR = "error"
MSG_RESET = "reset"
MSG_PING = "ping"
MSG_PONG = "pong"

# error codes carried by MSG_ERROR replies
ERR_BAD_FRAME = "bad_frame"  # not decodable msgpack / truncated / not a map
ERR_BAD_REQUEST = "bad_request"  # decodable but missing or ill-typed fields
ERR_BAD_OBSERVATION = "bad_observation"  # observation does not match the advertised spec
ERR_VERSION = "protocol_version"  # a request with another protocol version
ERR_INFERENCE = "inference_failed"  # the policy raised on this request
ERR_TEXT_FRAME = "text_frame"  # a text frame where binary msgpack was expected

# close codes (RFC 6455 range for applications: 4000-4999)
CLOSE_AUTH = 4401  # unused over the wire (auth fails at the HTTP upgrade with 401), kept for clients
CLOSE_VERSION = 4426

_ALLOWED_KINDS = frozenset("biuf")  # bool, signed int, unsigned int, float
MAX_NDIM = 8
MAX_LIST_LEN = 1 << 16  # elements of one msgpack array (lists in a frame are short: pose, history)
MAX_MAP_LEN = 1 << 12  # entries of one msgpack map


class ProtocolError(ValueError):
    """A frame or message that does not follow the protocol; ``code`` is one of the ERR_* values."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


# --------------------------------------------------------------------------------------
# numpy <-> msgpack
# --------------------------------------------------------------------------------------


def _encode_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _ALLOWED_KINDS:
            raise TypeError(f"cannot send numpy dtype {obj.dtype} (only bool/int/uint/float arrays)")
        a = np.ascontiguousarray(obj)
        return {"__ndarray__": True, "data": a.tobytes(), "dtype": a.dtype.str, "shape": list(a.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (tuple, set, frozenset)):
        return list(obj)
    raise TypeError(f"cannot serialise {type(obj).__name__} (the protocol carries maps, lists, str, numbers, bytes, arrays)")


_ARRAY_KEYS = ("__ndarray__", "__npgeneric__", "data", "dtype", "shape")


def _str_keys(obj: dict) -> dict:
    """openpi's arrays use bin keys (``b"__ndarray__"``): read them as their str names."""
    if not any(isinstance(k, bytes) for k in obj):
        return obj
    out = {}
    for k, v in obj.items():
        name = k.decode("utf-8", "replace") if isinstance(k, bytes) else k
        if name in _ARRAY_KEYS and name in out:
            raise ProtocolError(ERR_BAD_FRAME, f"array map has {name!r} twice (as str and as bin)")
        out[name] = v
    return out


def _allowed_dtype(name: Any) -> np.dtype:
    if not isinstance(name, str) or len(name) > 16:
        raise ProtocolError(ERR_BAD_FRAME, f"array dtype must be a short string such as '<f4', got {type(name).__name__}")
    try:
        dtype = np.dtype(name)
    except (TypeError, ValueError) as e:
        raise ProtocolError(ERR_BAD_FRAME, f"array dtype {name!r} is not a numpy dtype: {e}") from None
    if dtype.kind not in _ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise ProtocolError(ERR_BAD_FRAME, f"array dtype {name!r} is not allowed (bool/int/uint/float only)")
    return dtype


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _decode_hook(obj: dict) -> Any:
    has_array = "__ndarray__" in obj or b"__ndarray__" in obj
    has_generic = "__npgeneric__" in obj or b"__npgeneric__" in obj
    if not (has_array or has_generic):
        return obj
    obj = _str_keys(obj)
    if has_generic and not has_array:
        if obj.get("__npgeneric__") is not True:
            return obj
        dtype = _allowed_dtype(obj.get("dtype"))
        data = obj.get("data")
        if not isinstance(data, (bool, int, float)):
            raise ProtocolError(ERR_BAD_FRAME, "numpy scalar data must be a number")
        if dtype.kind in "iu" and not (isinstance(data, int) and np.iinfo(dtype).min <= data <= np.iinfo(dtype).max):
            raise ProtocolError(ERR_BAD_FRAME, f"numpy scalar {data!r} does not fit {dtype.str}")
        return dtype.type(data).item()
    if obj.get("__ndarray__") is not True:
        return obj
    if not all(k in obj for k in ("data", "dtype", "shape")):
        raise ProtocolError(ERR_BAD_FRAME, "malformed array: it needs data, dtype and shape")
    dtype = _allowed_dtype(obj["dtype"])
    shape, data = obj["shape"], obj["data"]
    if not isinstance(shape, list) or not all(_is_int(s) for s in shape):
        raise ProtocolError(ERR_BAD_FRAME, "array shape must be a list of integers")
    if not isinstance(data, (bytes, bytearray)):
        raise ProtocolError(ERR_BAD_FRAME, "array data must be msgpack bin")
    if len(shape) > MAX_NDIM or any(s < 0 for s in shape):
        raise ProtocolError(ERR_BAD_FRAME, f"bad array shape {list(shape)}")
    n = math.prod(shape)
    if n * dtype.itemsize != len(data):
        raise ProtocolError(
            ERR_BAD_FRAME, f"array of shape {list(shape)} and dtype {dtype.str} needs {n * dtype.itemsize} bytes, got {len(data)}"
        )
    # frombuffer gives a read-only view on the frame; copy so receivers may write.
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def _ext_hook(code: int, data: bytes) -> Any:
    raise ProtocolError(ERR_BAD_FRAME, f"msgpack extension type {code} is not part of the protocol")


_PLAIN = (dict, list, str, bytes, int, float, bool, type(None), np.ndarray)


def _refuse_foreign(obj: Any) -> None:
    """Anything but maps, lists, str, bytes, numbers, nil and arrays (e.g. a Timestamp) is refused."""
    stack = [obj]
    while stack:
        x = stack.pop()
        if not isinstance(x, _PLAIN) or isinstance(x, np.generic):
            raise ProtocolError(ERR_BAD_FRAME, f"msgpack value of type {type(x).__name__} (an extension type) is not part of the protocol")
        if isinstance(x, dict):
            stack.extend(x.keys())
            stack.extend(x.values())
        elif isinstance(x, list):
            stack.extend(x)


def packb(obj: Any) -> bytes:
    """Serialise a message (maps, lists, str, numbers, bytes, numpy arrays) to one binary frame."""
    return msgpack.packb(obj, default=_encode_default, use_bin_type=True)


def unpackb(data: bytes | bytearray | memoryview, max_bytes: int | None = None) -> Any:
    """Decode one binary frame; raises ``ProtocolError`` (never anything else) on a bad frame."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(ERR_TEXT_FRAME, "expected a binary msgpack frame, got a text frame")
    if max_bytes is not None and len(data) > max_bytes:
        raise ProtocolError(ERR_BAD_FRAME, f"frame of {len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        obj = msgpack.unpackb(
            data,
            object_hook=_decode_hook,
            ext_hook=_ext_hook,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_array_len=MAX_LIST_LEN,  # bounds the decode (and the walk below) of a hostile frame;
            max_map_len=MAX_MAP_LEN,  # array payloads are bin, not lists
        )
    except ProtocolError:
        raise
    except msgpack.ExtraData:
        raise ProtocolError(ERR_BAD_FRAME, "trailing bytes after the msgpack message") from None
    except (ValueError, TypeError, msgpack.UnpackException, RecursionError, OverflowError, MemoryError) as e:
        # truncated frames raise ValueError("Unpack failed: incomplete input"), ext types TypeError
        raise ProtocolError(ERR_BAD_FRAME, f"not a valid msgpack frame: {e}") from None
    _refuse_foreign(obj)
    return obj


# --------------------------------------------------------------------------------------
# messages
# --------------------------------------------------------------------------------------


def make_infer(
    request_id: int,
    observation: dict[str, Any],
    instruction: str,
    history: list[Any] | None = None,
    episode_id: str | None = None,
    robot: str | None = None,
) -> dict[str, Any]:
    """An ``infer`` message; ``robot``: the embodiment that acts (one of the metadata's
    ``robots``), whose behaviors the policy chooses among; None: no restriction."""
    msg: dict[str, Any] = {
        "type": MSG_INFER,
        "v": PROTOCOL_VERSION,
        "id": int(request_id),
        "instruction": str(instruction),
        "observation": observation,
    }
    if history:
        msg["history"] = list(history)
    if episode_id is not None:
        msg["episode_id"] = str(episode_id)
    if robot is not None:
        msg[ROBOT_KEY] = str(robot)
    return msg


ROBOT_KEY = "robot"  # the optional embodiment field of an infer (and an openpi) request


def check_robot(value: Any, served: Any) -> str | None:
    """The request's ``robot`` field: None (absent or nil: no restriction) or one of ``served``
    (the metadata's ``robots``); anything else is ``ProtocolError(ERR_BAD_REQUEST)`` naming the field."""
    if value is None:
        return None
    if not isinstance(value, str) or value not in served:
        raise ProtocolError(ERR_BAD_REQUEST, f"'{ROBOT_KEY}' must be one of {sorted(served)} or absent, got {_short(value)}")
    return value


def make_error(code: str, message: str, request_id: int | None = None) -> dict[str, Any]:
    return {"type": MSG_ERROR, "v": PROTOCOL_VERSION, "id": request_id, "code": code, "message": str(message)}


def check_message(msg: Any) -> dict[str, Any]:
    """Check the envelope every client->server message shares; returns it."""
    if not isinstance(msg, dict):
        raise ProtocolError(ERR_BAD_REQUEST, f"a message must be a msgpack map, got {type(msg).__name__}")
    mtype = msg.get("type")
    if not isinstance(mtype, str):
        raise ProtocolError(ERR_BAD_REQUEST, "message has no 'type' string")
    v = msg.get("v", PROTOCOL_VERSION)
    if not _is_int(v):  # true, 1.0, [1] and arrays are not version 1
        raise ProtocolError(ERR_VERSION, f"'v' must be an integer protocol version, got {type(v).__name__}")
    if v != PROTOCOL_VERSION:
        raise ProtocolError(ERR_VERSION, f"protocol version {v!r} is not supported (server speaks {PROTOCOL_VERSION})")
    rid = msg.get("id")
    if rid is not None and not _is_int(rid):
        raise ProtocolError(ERR_BAD_REQUEST, "'id' must be an integer")
    return msg


def observation_to_wire(obs: Any) -> dict[str, Any]:
    """``mobilevla.types.Observation`` (or a dict of the same fields) -> the wire map."""
    if isinstance(obs, dict):
        return obs
    out: dict[str, Any] = {"rgb": obs.rgb}
    if obs.depth is not None:
        out["depth"] = obs.depth
    if obs.points is not None:
        out["points"] = obs.points
        out["points_frame"] = obs.points_frame
    if obs.intrinsics is not None:
        out["intrinsics"] = obs.intrinsics.to_dict()
    if obs.pose is not None:
        out["pose"] = obs.pose.to_list()
    out["timestamp"] = float(obs.timestamp)
    return out


def check_observation(wire: Any, spec: dict[str, Any]) -> dict[str, Any]:
    """Validate a wire observation against the server's advertised ``observation_spec``.

    ``spec`` maps key -> {"dtype": str, "shape": [..], "required": bool}; ``None`` in a shape
    is a free dimension. Raises ``ProtocolError(ERR_BAD_OBSERVATION)`` naming the key.
    """
    if not isinstance(wire, dict):
        raise ProtocolError(ERR_BAD_OBSERVATION, "'observation' must be a map")
    for key, s in spec.items():
        if key not in wire or wire[key] is None:
            if s.get("required", True):
                raise ProtocolError(ERR_BAD_OBSERVATION, f"observation.{key} is missing")
            continue
        a = wire[key]
        if not isinstance(a, np.ndarray):
            raise ProtocolError(ERR_BAD_OBSERVATION, f"observation.{key} must be an array")
        if a.dtype != np.dtype(s["dtype"]):
            raise ProtocolError(ERR_BAD_OBSERVATION, f"observation.{key} must be {s['dtype']}, got {a.dtype}")
        shape = s["shape"]
        if a.ndim != len(shape) or any(e is not None and e != g for e, g in zip(shape, a.shape)):
            raise ProtocolError(
                ERR_BAD_OBSERVATION, f"observation.{key} has shape {list(a.shape)}, expected {shape} (None = any)"
            )
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise ProtocolError(ERR_BAD_OBSERVATION, f"observation.{key} holds NaN or infinite values")
        if key == "points" and a.size and float(np.abs(a[..., :3]).max()) > MAX_COORD_M:
            raise ProtocolError(ERR_BAD_OBSERVATION, f"observation.points has coordinates beyond {MAX_COORD_M:g} m")
        if key == "depth" and a.size and (float(a.min()) < 0 or float(a.max()) > MAX_COORD_M):
            raise ProtocolError(ERR_BAD_OBSERVATION, f"observation.depth must lie in [0, {MAX_COORD_M:g}] m (0: invalid pixel)")
    _check_intrinsics(wire.get("intrinsics"))
    pose = wire.get("pose")
    if pose is not None and not (
        isinstance(pose, list) and len(pose) == 3 and all(_finite_number(v, MAX_COORD_M) for v in pose)
    ):
        raise ProtocolError(ERR_BAD_OBSERVATION, f"observation.pose must be [x, y, yaw] of finite numbers within {MAX_COORD_M:g}")
    pf = wire.get("points_frame", "robot")
    if not isinstance(pf, str) or pf not in ("robot", "camera", "world"):
        raise ProtocolError(ERR_BAD_OBSERVATION, f"observation.points_frame must be robot|camera|world, got {_short(pf)}")
    ts = wire.get("timestamp", 0.0)
    if not _finite_number(ts, 1e12):
        raise ProtocolError(ERR_BAD_OBSERVATION, "observation.timestamp must be a finite number of seconds")
    return wire


# Sanity bounds of a wire observation: anything beyond them is a broken sensor or a hostile
# frame (a point at 3e38 m turns the model's velocities into NaN).
MAX_COORD_M = 1e4  # points, depth and pose coordinates (metres)
MAX_IMAGE_SIDE = 16384  # intrinsics width / height (pixels)
MAX_FOCAL_PX = 1e6


def _finite_number(v: Any, bound: float) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and abs(v) <= bound


def _short(v: Any) -> str:
    return repr(v)[:60] if isinstance(v, (str, int, float, type(None))) else f"a {type(v).__name__}"


def _check_intrinsics(intr: Any) -> None:
    if intr is None:
        return
    keys = ("fx", "fy", "cx", "cy", "width", "height")
    if not (isinstance(intr, dict) and all(k in intr for k in keys)):
        raise ProtocolError(ERR_BAD_OBSERVATION, "observation.intrinsics must be a map with fx, fy, cx, cy, width, height")
    for k in ("width", "height"):
        v = intr[k]
        if not (_is_int(v) or (isinstance(v, float) and v.is_integer())) or not 1 <= v <= MAX_IMAGE_SIDE:
            raise ProtocolError(ERR_BAD_OBSERVATION, f"observation.intrinsics.{k} must be an integer in [1, {MAX_IMAGE_SIDE}], got {_short(v)}")
    for k in ("fx", "fy"):
        if not _finite_number(intr[k], MAX_FOCAL_PX) or intr[k] <= 0:
            raise ProtocolError(ERR_BAD_OBSERVATION, f"observation.intrinsics.{k} must be a finite number in (0, {MAX_FOCAL_PX:g}], got {_short(intr[k])}")
    for k, side in (("cx", "width"), ("cy", "height")):
        lim = 4 * float(intr[side])
        if not _finite_number(intr[k], lim):
            raise ProtocolError(ERR_BAD_OBSERVATION, f"observation.intrinsics.{k} must be a finite number within +-4 x {side}, got {_short(intr[k])}")


def wire_to_observation(wire: dict[str, Any]):
    """The wire map -> ``mobilevla.types.Observation`` (server side)."""
    from ..types import CameraIntrinsics, Observation, Pose2D

    intr = wire.get("intrinsics")
    pose = wire.get("pose")
    try:
        return Observation(
            rgb=wire["rgb"],
            depth=wire.get("depth"),
            points=wire.get("points"),
            intrinsics=CameraIntrinsics.from_dict(intr) if intr is not None else None,
            pose=Pose2D(*[float(v) for v in pose]) if pose is not None else None,
            points_frame=wire.get("points_frame", "robot"),
            timestamp=float(wire.get("timestamp", 0.0)),
        )
    except (ValueError, TypeError, KeyError) as e:
        raise ProtocolError(ERR_BAD_OBSERVATION, str(e)) from None


__all__ = [
    "PROTOCOL_VERSION",
    "PROTOCOL_NAME",
    "ProtocolError",
    "packb",
    "unpackb",
    "make_infer",
    "make_error",
    "check_message",
    "check_robot",
    "ROBOT_KEY",
    "check_observation",
    "observation_to_wire",
    "wire_to_observation",
]
