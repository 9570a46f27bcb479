"""The robot-side policy client: numpy, msgpack and websockets only (no torch, no mujoco).

    client = PolicyClient("ws://gpu-box:8765", api_key="...")
    meta = client.connect()            # the server's metadata handshake
    reply = client.infer(obs, "go to the kitchen", robot="go2")  # robot: the embodiment that acts
    reply.action, reply.reasoning, reply.timing_ms

Raises ``ServerError`` for an error reply (the connection stays usable) and
``ConnectionLost`` when the connection is gone or a reply does not come in time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from ..types import TaskAction
from . import protocol as P


class ConnectionLost(ConnectionError):
    """The server is unreachable, closed the connection, or did not reply in time."""


class ServerError(RuntimeError):
    """The server answered with an error message (``code`` is one of protocol.ERR_*)."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class AuthError(ConnectionLost):
    """The server refused the API key (HTTP 401 at the upgrade)."""


@dataclass
class InferReply:
    action: TaskAction
    reasoning: str
    answer: str
    well_formed: bool
    behavior_probs: dict[str, float]
    server_timing_ms: dict[str, float]
    model_timing_ms: dict[str, float]
    # measured here: serialise (pack), rtt (send -> reply received), deserialise (unpack + action)
    client_timing_ms: dict[str, float] = field(default_factory=dict)
    request_id: int = 0


class PolicyClient:
    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        open_timeout_s: float = 5.0,
        request_timeout_s: float = 5.0,
        max_frame_bytes: int = 16 * 1024 * 1024,
    ):
        self.url = url
        self.api_key = api_key
        self.open_timeout_s = open_timeout_s
        self.request_timeout_s = request_timeout_s
        self.max_frame_bytes = max_frame_bytes
        self.metadata: dict[str, Any] | None = None
        self._ws = None
        self._next_id = 1

    @property
    def connected(self) -> bool:
        return self._ws is not None

    def connect(self) -> dict[str, Any]:
        from websockets.exceptions import InvalidStatus, WebSocketException
        from websockets.sync.client import connect

        self.close()
        headers = {"X-API-Key": self.api_key} if self.api_key else None
        kw = dict(additional_headers=headers, open_timeout=self.open_timeout_s, max_size=self.max_frame_bytes, compression=None)
        try:
            try:
                ws = connect(self.url, legacy=True, **kw)  # websockets >= 17: a plain connection object
            except TypeError:
                ws = connect(self.url, **kw)  # older websockets: no 'legacy' flag
        except InvalidStatus as e:
            code = e.response.status_code
            if code == 401:
                raise AuthError(f"{self.url}: the server refused the API key (401)") from None
            raise ConnectionLost(f"{self.url}: HTTP {code} at the websocket upgrade") from None
        except (OSError, TimeoutError, WebSocketException) as e:
            raise ConnectionLost(f"{self.url}: cannot connect ({type(e).__name__}: {e})") from None
        try:
            meta = P.unpackb(ws.recv(timeout=self.open_timeout_s))
        except Exception as e:
            ws.close()
            raise ConnectionLost(f"{self.url}: no metadata from the server ({type(e).__name__}: {e})") from None
        if not isinstance(meta, dict) or meta.get("type") != P.MSG_METADATA:
            ws.close()
            raise ConnectionLost(f"{self.url}: the first message is not the metadata handshake")
        if meta.get("protocol_version") != P.PROTOCOL_VERSION:
            ws.close()
            raise ConnectionLost(
                f"{self.url}: server speaks protocol {meta.get('protocol_version')!r}, this client {P.PROTOCOL_VERSION}"
            )
        self._ws = ws
        self.metadata = meta
        return meta

    def _roundtrip(self, msg: dict[str, Any]) -> tuple[dict[str, Any], float, float, float]:
        """Send one message, wait for its reply. Returns (reply, pack_ms, rtt_ms, unpack_ms)."""
        if self._ws is None:
            raise ConnectionLost("not connected")
        from websockets.exceptions import ConnectionClosed

        t0 = time.perf_counter()
        frame = P.packb(msg)
        t1 = time.perf_counter()
        try:
            self._ws.send(frame)
            while True:
                data = self._ws.recv(timeout=self.request_timeout_s)
                t2 = time.perf_counter()
                reply = P.unpackb(data)
                if not isinstance(reply, dict):
                    raise ConnectionLost("the server sent something that is not a message map")
                if reply.get("id") in (msg.get("id"), None):
                    break  # replies to earlier, abandoned requests are skipped
        except TimeoutError:
            self.close()
            raise ConnectionLost(f"no reply within {self.request_timeout_s:.2f} s") from None
        except (ConnectionClosed, OSError) as e:
            self.close()
            raise ConnectionLost(f"connection lost: {e}") from None
        except P.ProtocolError as e:
            self.close()
            raise ConnectionLost(f"undecodable reply from the server: {e}") from None
        t3 = time.perf_counter()
        return reply, (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3

    def infer(self, observation: Any, instruction: str, history: list | None = None, episode_id: str | None = None,
              robot: str | None = None) -> InferReply:
        """``robot``: the embodiment that acts (one of the metadata's ``robots``); the policy then
        answers with that robot's behaviors only. None: no restriction."""
        rid = self._next_id
        self._next_id += 1
        t0 = time.perf_counter()
        msg = P.make_infer(rid, P.observation_to_wire(observation), instruction, history, episode_id, robot)
        build_ms = (time.perf_counter() - t0) * 1e3
        reply, pack_ms, rtt_ms, unpack_ms = self._roundtrip(msg)
        if reply.get("type") == P.MSG_ERROR:
            raise ServerError(str(reply.get("code")), str(reply.get("message")))
        t0 = time.perf_counter()
        try:
            action = TaskAction.from_dict(reply["action"])
        except (KeyError, TypeError, ValueError) as e:
            raise ServerError(P.ERR_BAD_REQUEST, f"malformed action in the reply: {e}") from None
        out = InferReply(
            action=action,
            reasoning=str(reply.get("reasoning", "")),
            answer=str(reply.get("answer", "")),
            well_formed=bool(reply.get("well_formed", True)),
            behavior_probs=dict(reply.get("behavior_probs") or {}),
            server_timing_ms={k: float(v) for k, v in (reply.get("timing_ms") or {}).items()},
            model_timing_ms={k: float(v) for k, v in (reply.get("model_timing_ms") or {}).items()},
            request_id=rid,
        )
        out.client_timing_ms = {
            "serialise": build_ms + pack_ms,
            "rtt": rtt_ms,
            "deserialise": unpack_ms + (time.perf_counter() - t0) * 1e3,
        }
        return out

    def ping(self) -> float:
        """Round trip of a ping message in ms."""
        reply, _, rtt, _ = self._roundtrip({"type": P.MSG_PING, "v": P.PROTOCOL_VERSION, "id": self._next_id})
        self._next_id += 1
        return rtt

    def send_raw(self, frame: bytes | str) -> dict[str, Any]:
        """Send a frame as is and return the decoded reply (fault tests, debugging)."""
        if self._ws is None:
            raise ConnectionLost("not connected")
        self._ws.send(frame)
        return P.unpackb(self._ws.recv(timeout=self.request_timeout_s))

    def close(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            try:
                ws.close()
            except Exception:
                pass

    def __enter__(self) -> "PolicyClient":
        if self._ws is None:
            self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
