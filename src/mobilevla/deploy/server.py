"""The remote policy server: WebSocket + msgpack (``docs/protocol.md``).

One asyncio event loop owns every connection; one worker thread runs the model. Requests
from all connected robots go into one queue; the batcher takes what is there (up to
``max_batch``, waiting at most ``batch_window_ms`` for robots that have not sent yet) and
answers the whole batch with one ``act_batch`` call. A connection's bad frame is answered
with an error message on that connection only (whatever is wrong with it: every failure
while reading a frame is that frame's fault, never the server's); a batch that raises is
retried request by request so that one robot's bad observation never fails another's.
Requests are bounded before they are queued (``deploy.limits``). A map without our
envelope is an openpi request (``deploy.openpi``), answered in openpi's layout. A request
may name its robot (``robot``, one of the metadata's ``robots``); each row of a batch goes
to ``infer_batch`` with its own robot, so robots of different kinds share a batch and each
gets its own embodiment's behaviors.

    backend = MobileVLABackend.from_checkpoint("ckpt/")
    with run_server_in_thread(backend, ServerConfig(port=0)) as handle:
        print(handle.url)
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Iterator, Protocol, Sequence

from ..sim.robots import ROBOTS
from ..types import Observation, PolicyOutput
from . import openpi
from . import protocol as P
from .config import ServerConfig
from .limits import check_text_fields

log = logging.getLogger("mobilevla.deploy.server")


class PolicyBackend(Protocol):
    """What the server needs from a policy."""

    def metadata(self) -> dict[str, Any]:
        """model_id, behaviors, action_limits, observation_spec, control_rate_hz (docs/protocol.md);
        optionally robots (the embodiments a request may name; default: ``sim.robots``)."""

    def infer_batch(
        self, observations: Sequence[Observation], instructions: Sequence[str], histories: Sequence[list | None],
        robots: Sequence[str | None] | None = None,
    ) -> list[PolicyOutput]:
        """One output per row; ``robots``: each row's embodiment (None: unrestricted)."""


@dataclass
class _Pending:
    conn_id: int
    request_id: int | None
    observation: Observation
    instruction: str
    history: list | None
    robot: str | None  # the embodiment the request named (None: unrestricted)
    t_enqueued: float
    decode_ms: float
    future: asyncio.Future = field(repr=False)


def api_key_from_headers(headers: Any) -> str | None:
    key = headers.get("X-API-Key")
    if key:
        return key
    auth = headers.get("Authorization") or ""
    for scheme in ("bearer ", "api-key "):  # Api-Key: openpi's client
        if auth.lower().startswith(scheme):
            return auth[len(scheme):].strip()
    return None


class PolicyServer:
    def __init__(self, backend: PolicyBackend, config: ServerConfig | None = None, api_key: str | None = None):
        self.backend = backend
        self.config = config or ServerConfig()
        self.api_key = api_key or None
        meta = dict(backend.metadata())
        self._spec = meta.get("observation_spec", {})
        # the embodiments a request may name (protocol.check_robot)
        meta["robots"] = sorted(str(r) for r in (meta.get("robots") or ROBOTS))
        self._robots = frozenset(meta["robots"])
        self._metadata = {
            "type": P.MSG_METADATA,
            "v": P.PROTOCOL_VERSION,
            "protocol": P.PROTOCOL_NAME,
            "protocol_version": P.PROTOCOL_VERSION,
            "control_rate_hz": float(meta.pop("control_rate_hz", self.config.control_rate_hz)),
            "max_batch": self.config.max_batch,
            "max_frame_bytes": self.config.max_frame_bytes,
            "limits": {
                "max_instruction_chars": self.config.max_instruction_chars,
                "max_history_entries": self.config.max_history_entries,
                "max_history_entry_bytes": self.config.max_history_entry_bytes,
            },
            **meta,
        }
        self._queue: asyncio.Queue[_Pending] | None = None
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        self._connections: dict[int, Any] = {}
        self._next_conn = 0
        self.stats = {"requests": 0, "batches": 0, "errors": 0, "max_batch_seen": 0}
        self._server = None

    @property
    def metadata(self) -> dict[str, Any]:
        return dict(self._metadata)

    # ---------------------------------------------------------------- HTTP side
    def _process_request(self, connection, request):
        if request.path.split("?", 1)[0] == "/healthz":
            return connection.respond(200, "ok\n")
        if self.api_key is not None:
            given = api_key_from_headers(request.headers)
            if given is None or not hmac.compare_digest(given.encode(), self.api_key.encode()):
                return connection.respond(401, "missing or wrong API key (send it as 'X-API-Key: KEY' or "
                                          "'Authorization: Api-Key KEY')\n")
        return None

    # ---------------------------------------------------------------- per connection
    async def _handler(self, ws) -> None:
        conn_id = self._next_conn
        self._next_conn += 1
        self._connections[conn_id] = ws
        try:
            await ws.send(P.packb(self._metadata))
            async for frame in ws:
                reply = await self._handle_frame(conn_id, frame)
                await ws.send(reply if isinstance(reply, (bytes, str)) else P.packb(reply))
        except Exception as e:  # a connection's failure is that connection's only
            from websockets.exceptions import ConnectionClosed

            if not isinstance(e, ConnectionClosed):
                log.warning("connection %d ended by %s: %s", conn_id, type(e).__name__, e)
        finally:
            self._connections.pop(conn_id, None)

    def _error(self, code: str, message: str, rid: Any, openpi_mode: bool) -> dict[str, Any] | str:
        self.stats["errors"] += 1
        return openpi.error_text(code, message) if openpi_mode else P.make_error(code, message, rid)

    async def _handle_frame(self, conn_id: int, frame: Any) -> dict[str, Any] | bytes | str:
        """One frame -> its reply: our message map, or openpi's packed reply / error text."""
        t0 = time.perf_counter()
        rid, openpi_mode = None, False
        try:
            msg = P.unpackb(frame, self.config.max_frame_bytes)
            openpi_mode = self.config.openpi and openpi.is_openpi_request(msg)
            if openpi_mode:
                instruction, history = self._check_text(msg, openpi.PROMPT_KEY)
                robot = P.check_robot(msg.get(P.ROBOT_KEY), self._robots)
                wire = P.check_observation(openpi.openpi_to_wire(msg, self._spec), self._spec)
            else:
                msg = P.check_message(msg)
                rid = msg.get("id")
                mtype = msg["type"]
                if mtype == P.MSG_PING:
                    return {"type": P.MSG_PONG, "v": P.PROTOCOL_VERSION, "id": rid, "server_time": time.time()}
                if mtype == P.MSG_RESET:
                    return {"type": P.MSG_RESET, "v": P.PROTOCOL_VERSION, "id": rid, "ok": True}
                if mtype != P.MSG_INFER:
                    raise P.ProtocolError(P.ERR_BAD_REQUEST, f"unknown message type {mtype!r} (infer, ping, reset)")
                instruction, history = self._check_text(msg, "instruction")
                robot = P.check_robot(msg.get(P.ROBOT_KEY), self._robots)
                wire = P.check_observation(msg.get("observation"), self._spec)
            obs = P.wire_to_observation(wire)
        except P.ProtocolError as e:
            return self._error(e.code, e.message, rid, openpi_mode)
        except Exception as e:  # anything else a frame can provoke is still the frame's fault
            log.debug("bad request on connection %d: %s: %s", conn_id, type(e).__name__, e)
            return self._error(P.ERR_BAD_REQUEST, f"{type(e).__name__}: {e}", rid, openpi_mode)
        decode_ms = (time.perf_counter() - t0) * 1e3
        fut = asyncio.get_running_loop().create_future()
        assert self._queue is not None
        self._queue.put_nowait(_Pending(conn_id, rid, obs, instruction, history, robot, time.perf_counter(), decode_ms, fut))
        reply = await fut
        return openpi.openpi_reply(reply) if openpi_mode else reply

    def _check_text(self, msg: dict[str, Any], instruction_key: str) -> tuple[str, list | None]:
        c = self.config
        return check_text_fields(msg, c.max_instruction_chars, c.max_history_entries, c.max_history_entry_bytes,
                                 instruction_key)

    # ---------------------------------------------------------------- batching
    async def _batch_loop(self) -> None:
        loop = asyncio.get_running_loop()
        assert self._queue is not None
        window = self.config.batch_window_ms / 1e3
        while True:
            batch = [await self._queue.get()]
            deadline = loop.time() + window
            while len(batch) < self.config.max_batch:
                if not self._queue.empty():
                    batch.append(self._queue.get_nowait())
                    continue
                # every connected robot already has a request in: no reason to wait
                waiting = {p.conn_id for p in batch}
                if len(waiting) >= len(self._connections):
                    break
                remaining = deadline - loop.time()
                if remaining <= 0:
                    break
                try:
                    batch.append(await asyncio.wait_for(self._queue.get(), remaining))
                except asyncio.TimeoutError:
                    break
            live = [p for p in batch if not p.future.done()]
            if not live:
                continue
            replies = await loop.run_in_executor(self._executor, self._run_batch, live)
            for p, r in zip(live, replies):
                if not p.future.done():
                    p.future.set_result(r)

    def _run_batch(self, batch: list[_Pending]) -> list[dict[str, Any]]:
        t0 = time.perf_counter()
        n = len(batch)
        self.stats["batches"] += 1
        self.stats["requests"] += n
        self.stats["max_batch_seen"] = max(self.stats["max_batch_seen"], n)
        try:
            outs: list[PolicyOutput | Exception] = list(
                self.backend.infer_batch([p.observation for p in batch], [p.instruction for p in batch], [p.history for p in batch],
                                         robots=[p.robot for p in batch])
            )
            if len(outs) != n:
                raise RuntimeError(f"backend returned {len(outs)} outputs for {n} requests")
        except Exception as e:
            if n == 1:
                outs = [e]
            else:  # find the culprit: one bad request must not fail the others
                log.warning("batch of %d failed (%s); retrying one by one", n, e)
                outs = []
                for p in batch:
                    try:
                        outs.append(self.backend.infer_batch([p.observation], [p.instruction], [p.history], robots=[p.robot])[0])
                    except Exception as e1:
                        outs.append(e1)
        infer_ms = (time.perf_counter() - t0) * 1e3
        replies = []
        for p, out in zip(batch, outs):
            queue_ms = (t0 - p.t_enqueued) * 1e3
            if isinstance(out, Exception):
                self.stats["errors"] += 1
                replies.append(P.make_error(P.ERR_INFERENCE, f"{type(out).__name__}: {out}", p.request_id))
                continue
            model_t = {k: float(v) for k, v in (out.timing_ms or {}).items()}
            decoding = float(model_t.get("decode", 0.0))
            timing = {
                "decode_request": p.decode_ms,
                "queue": queue_ms,
                "inference": max(infer_ms - decoding, 0.0),
                "action_decoding": decoding,
                "batch_size": float(n),
            }
            timing["server_total"] = p.decode_ms + queue_ms + infer_ms
            replies.append(
                {
                    "type": P.MSG_ACTION,
                    "v": P.PROTOCOL_VERSION,
                    "id": p.request_id,
                    "robot": p.robot,  # the embodiment whose behaviors were chosen among (None: all)
                    "action": out.action.to_dict(),
                    "reasoning": out.reasoning,
                    "answer": out.answer,
                    "well_formed": bool(out.well_formed),
                    "behavior_probs": {k: float(v) for k, v in (out.behavior_probs or {}).items()},
                    "model_timing_ms": model_t,
                    "timing_ms": timing,
                }
            )
        return replies

    # ---------------------------------------------------------------- lifecycle
    async def serve(self, ready: "threading.Event | None" = None, stop: "asyncio.Event | None" = None) -> None:
        from websockets.asyncio.server import serve

        self._queue = asyncio.Queue()
        batcher = asyncio.create_task(self._batch_loop())
        cfg = self.config
        try:
            # leaving this block closes every connection and waits for its handler, so the batcher
            # must outlive it: a handler awaiting its request's reply would otherwise wait forever
            async with serve(
                self._handler,
                cfg.host,
                cfg.port,
                process_request=self._process_request,
                max_size=cfg.max_frame_bytes,
                compression=None,
                open_timeout=cfg.open_timeout_s,
                ping_interval=cfg.ping_interval_s or None,
                ping_timeout=cfg.ping_timeout_s or None,
            ) as server:
                self._server = server
                self.port = server.sockets[0].getsockname()[1]
                log.info("policy server on ws://%s:%d", cfg.host, self.port)
                if ready is not None:
                    ready.set()
                if stop is None:
                    await asyncio.Future()
                else:
                    await stop.wait()
        finally:
            batcher.cancel()
        self._executor.shutdown(wait=False, cancel_futures=True)

    def abort_connections(self) -> None:
        """Drop every connection without a closing handshake (what a crash looks like to robots)."""
        for ws in list(self._connections.values()):
            with contextlib.suppress(Exception):
                ws.transport.abort()


class ServerHandle:
    """A server running on its own event loop in a background thread (tests, benchmarks)."""

    def __init__(self, server: PolicyServer):
        self.server = server
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="policy-server", daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)

        async def main():
            self._stop = asyncio.Event()
            await self.server.serve(self._ready, self._stop)

        try:
            self._loop.run_until_complete(main())
        except BaseException as e:  # surfaced by start()
            self._error = e
            self._ready.set()

    def start(self, timeout: float = 10.0) -> "ServerHandle":
        self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            raise RuntimeError(f"policy server did not start: {self._error!r}")
        return self

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        return f"ws://{self.server.config.host}:{self.port}"

    def stop(self, kill: bool = False, timeout: float = 10.0) -> None:
        """Stop; ``kill=True`` aborts the TCP connections first (no close frames), like a crash."""
        if not self._thread.is_alive():
            return
        if kill:
            self._loop.call_soon_threadsafe(self.server.abort_connections)
        if self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout)

    def __enter__(self) -> "ServerHandle":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


@contextlib.contextmanager
def run_server_in_thread(
    backend: PolicyBackend, config: ServerConfig | None = None, api_key: str | None = None
) -> Iterator[ServerHandle]:
    handle = ServerHandle(PolicyServer(backend, config, api_key)).start()
    try:
        yield handle
    finally:
        handle.stop()
