"""openpi-compatible requests on the policy server's port (docs/protocol.md, "openpi mode").

openpi's ``WebsocketClientPolicy`` (``openpi-client``) sends a plain observation map with no
``type`` / ``v`` / ``id`` envelope, packs arrays with bin keys (``b"__ndarray__"``, decoded by
``protocol.unpackb``) and expects a map of numpy arrays back; an error is a text frame,
which its client raises as ``RuntimeError``. This module maps such a request onto the
server's ``observation_spec`` and the server's reply back onto openpi's layout.

Observation keys (the first present wins):

* rgb: ``observation/image``, ``observation/exterior_image_1_left``, ``image``, ``rgb``,
  or the first entry of an ``images`` map; uint8 ``[H, W, 3]``, ``[3, H, W]`` or
  ``[T, H, W, 3]`` (the newest frame is used);
* depth (optional): ``observation/depth``, ``depth``; metres, ``[H, W]`` or ``[T, H, W]``;
* points (optional): ``observation/points``, ``points``; ``[N, 3 + C]`` in the robot frame;
* the instruction: ``prompt`` (the same limits as ``instruction``);
* the robot (optional): ``robot``, as in an ``infer`` request (one of the metadata's
  ``robots``). openpi's client sends none unless the observation map holds it; without it
  the policy chooses among all its behaviors, as for an ``infer`` request without one.

Everything else (``observation/state``, wrist images, ...) is ignored. numpy and msgpack only.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from . import protocol as P
from .preprocess import Preprocessor, resize_nearest

RGB_KEYS = ("observation/image", "observation/exterior_image_1_left", "image", "rgb")
DEPTH_KEYS = ("observation/depth", "depth")
POINT_KEYS = ("observation/points", "points")
PROMPT_KEY = "prompt"


def is_openpi_request(msg: Any) -> bool:
    """A map without our envelope's ``type`` is an openpi request."""
    return isinstance(msg, dict) and "type" not in msg


def _first(obs: dict, keys: tuple[str, ...]) -> tuple[str, Any] | None:
    for k in keys:
        if obs.get(k) is not None:
            return k, obs[k]
    return None


def _bad(message: str) -> P.ProtocolError:
    return P.ProtocolError(P.ERR_BAD_OBSERVATION, message)


def _rgb(obs: dict) -> np.ndarray:
    hit = _first(obs, RGB_KEYS)
    if hit is None and isinstance(obs.get("images"), dict) and obs["images"]:
        name = next(iter(obs["images"]))
        hit = (f"images.{name}", obs["images"][name])
    if hit is None:
        raise _bad(f"no image: send one of {list(RGB_KEYS)} or an 'images' map")
    key, a = hit
    if not isinstance(a, np.ndarray) or a.dtype != np.uint8:
        raise _bad(f"{key} must be a uint8 array, got {getattr(a, 'dtype', type(a).__name__)}")
    if a.ndim == 4:
        a = a[-1]
    if a.ndim == 3 and a.shape[0] == 3 and a.shape[-1] != 3:
        a = np.transpose(a, (1, 2, 0))
    if a.ndim != 3 or a.shape[-1] != 3 or 0 in a.shape:
        raise _bad(f"{key} must be [H, W, 3], [3, H, W] or [T, H, W, 3], got shape {list(a.shape)}")
    return np.ascontiguousarray(a)


def _depth(obs: dict, hw: tuple[int, int]) -> np.ndarray | None:
    hit = _first(obs, DEPTH_KEYS)
    if hit is None:
        return None
    key, a = hit
    if not isinstance(a, np.ndarray) or a.dtype.kind != "f":
        raise _bad(f"{key} must be a float array of metres")
    if a.ndim == 3:
        a = a[-1]
    if a.ndim != 2 or 0 in a.shape:
        raise _bad(f"{key} must be [H, W] or [T, H, W], got shape {list(a.shape)}")
    if not np.isfinite(a).all():
        raise _bad(f"{key} holds NaN or infinite values")
    return resize_nearest(a.astype(np.float32), *hw)


def _points(obs: dict) -> np.ndarray | None:
    hit = _first(obs, POINT_KEYS)
    if hit is None:
        return None
    key, a = hit
    if not isinstance(a, np.ndarray) or a.dtype.kind != "f" or a.ndim != 2 or a.shape[1] < 3:
        raise _bad(f"{key} must be a float array [N, 3 + C]")
    if not np.isfinite(a).all() or (a.size and float(np.abs(a[:, :3]).max()) > P.MAX_COORD_M):
        raise _bad(f"{key} must hold finite coordinates within {P.MAX_COORD_M:g} m")
    return a.astype(np.float32)


def openpi_to_wire(obs: dict, spec: dict) -> dict:
    """An openpi observation map -> our wire observation for ``spec`` (resized, frames repeated)."""
    from ..types import Observation

    rgb = _rgb(obs)
    depth = _depth(obs, rgb.shape[:2])
    points = _points(obs)
    try:
        o = Observation(rgb=rgb[None], depth=depth[None] if depth is not None else None, points=points)
    except ValueError as e:
        raise _bad(str(e)) from None
    return Preprocessor(spec)(o)  # stateless: every request stands alone


def _pack_default(obj: Any) -> Any:
    """openpi's msgpack-numpy layout (bin keys), which its ``unpackb`` turns back into arrays."""
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def openpi_reply(reply: dict) -> bytes | str:
    """Our ``action`` / ``error`` reply -> openpi's: a map of arrays and strings, or error text."""
    if reply.get("type") != P.MSG_ACTION:
        return f"{reply.get('code')}: {reply.get('message')}"
    act = reply["action"]
    timing = reply.get("timing_ms") or {}
    return packb({
        "actions": np.asarray([act["velocity"]], dtype=np.float32),  # [1, 3]: one step of (vx, vy, omega)
        "behavior": str(act["behavior"]),
        "reasoning": str(reply.get("reasoning", "")),
        "answer": str(reply.get("answer", "")),
        "server_timing": {"infer_ms": float(timing.get("server_total", 0.0))},
    })


def error_text(code: str, message: str) -> str:
    return f"{code}: {message}"


__all__ = ["is_openpi_request", "openpi_to_wire", "openpi_reply", "error_text", "packb", "RGB_KEYS", "DEPTH_KEYS",
           "POINT_KEYS", "PROMPT_KEY"]
