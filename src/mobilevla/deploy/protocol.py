"""The policy server's wire protocol: msgpack frames carrying numpy arrays, never pickle.

Written down (and versioned) in ``docs/protocol.md``. Only numpy, msgpack and the standard
library are imported here, so the robot side can use this module without torch or mujoco.

An array travels as a msgpack map ``{"__ndarray__": True, "data": <bin>, "dtype": "<f4",
"shape": [..]}`` (openpi's layout). Only plain numeric dtypes are accepted on decode
(bool, ints, uints, floats); object, string, void and structured dtypes are refused, so a
frame can never make the decoder build arbitrary Python objects.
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


def _decode_hook(obj: dict) -> Any:
    if obj.get("__ndarray__") is not True:
        return obj
    try:
        dtype = np.dtype(str(obj["dtype"]))
        shape = tuple(int(s) for s in obj["shape"])
        data = obj["data"]
    except (KeyError, TypeError, ValueError) as e:
        raise ProtocolError(ERR_BAD_FRAME, f"malformed array: {e}") from None
    if dtype.kind not in _ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise ProtocolError(ERR_BAD_FRAME, f"array dtype {obj['dtype']!r} is not allowed (bool/int/uint/float only)")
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
        return msgpack.unpackb(
            data,
            object_hook=_decode_hook,
            ext_hook=_ext_hook,
            raw=False,
            strict_map_key=True,
            use_list=True,
        )
    except ProtocolError:
        raise
    except msgpack.ExtraData:
        raise ProtocolError(ERR_BAD_FRAME, "trailing bytes after the msgpack message") from None
    except (ValueError, TypeError, msgpack.UnpackException, RecursionError) as e:
        # truncated frames raise ValueError("Unpack failed: incomplete input"), ext types TypeError
        raise ProtocolError(ERR_BAD_FRAME, f"not a valid msgpack frame: {e}") from None


# --------------------------------------------------------------------------------------
# messages
# --------------------------------------------------------------------------------------


def make_infer(
    request_id: int,
    observation: dict[str, Any],
    instruction: str,
    history: list[Any] | None = None,
    episode_id: str | None = None,
) -> dict[str, Any]:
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
    return msg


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
    if v != PROTOCOL_VERSION:
        raise ProtocolError(ERR_VERSION, f"protocol version {v!r} is not supported (server speaks {PROTOCOL_VERSION})")
    rid = msg.get("id")
    if rid is not None and (not isinstance(rid, int) or isinstance(rid, bool)):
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
    intr = wire.get("intrinsics")
    if intr is not None and not (isinstance(intr, dict) and all(k in intr for k in ("fx", "fy", "cx", "cy", "width", "height"))):
        raise ProtocolError(ERR_BAD_OBSERVATION, "observation.intrinsics must be a map with fx, fy, cx, cy, width, height")
    pose = wire.get("pose")
    if pose is not None and not (isinstance(pose, list) and len(pose) == 3 and all(isinstance(v, (int, float)) for v in pose)):
        raise ProtocolError(ERR_BAD_OBSERVATION, "observation.pose must be [x, y, yaw]")
    pf = wire.get("points_frame", "robot")
    if pf not in ("robot", "camera", "world"):
        raise ProtocolError(ERR_BAD_OBSERVATION, f"observation.points_frame must be robot|camera|world, got {pf!r}")
    return wire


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
    "check_observation",
    "observation_to_wire",
    "wire_to_observation",
]
