"""``robomutual serve``: a trained policy behind a WebSocket, on openpi's wire protocol.

    robomutual serve --policy=<train run>/checkpoints/last                     # ws://127.0.0.1:8000
    openssl rand -hex 16 > ~/.robomutual_token
    robomutual serve --policy=... --host=0.0.0.0 --port=8000 --token_file=~/.robomutual_token
    curl localhost:8000/readyz; curl localhost:8000/metadata

On connect the server sends its metadata (also ``GET /metadata``, JSON); then each binary frame is one request
(``serving.protocol``) answered with one reply, or with a text frame naming what was wrong (the connection stays
open). ``GET /healthz`` answers whenever the process is up (inference runs on a worker thread, never on the
event loop); ``GET /readyz`` once the model has loaded and run once. Connections that arrive while the model
loads wait for the metadata; if loading fails they are closed with code 1011 and the reason, and the server
exits with the error. A request whose client disconnects while it waits in the queue is dropped unrun.

Security: the server binds 127.0.0.1 unless told otherwise, and any other address needs a token (``--token_file``,
``$ROBOMUTUAL_TOKEN``, or ``--token``, which shows in ``ps``): the handshake must carry exactly one
``Authorization: Api-Key <token>`` header (what openpi's client sends), checked before any model work; refusals
are logged with the client's address, never with what it sent. Frames larger than ``--max_message_mb`` (8) close
the connection with code 1009; at most 4 frames are buffered per connection and ``--max_connections`` (64) are
accepted. Frames are msgpack with
numeric arrays only: nothing is ever unpickled. The server speaks plain ws://; for a network you do not trust,
put a TLS proxy in front (for example Caddy ``reverse_proxy 127.0.0.1:8000`` or nginx ``proxy_pass`` with
``proxy_http_version 1.1`` and the Upgrade/Connection headers) and connect to wss://.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import math
import secrets
import signal
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any

from websockets.asyncio.server import ServerConnection
from websockets.asyncio.server import serve as ws_serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode
from websockets.http11 import Request as HttpRequest
from websockets.http11 import Response

import robomutual
from robomutual.errors import InputError, short_repr
from robomutual.serving.batcher import Batcher, Job, Overloaded
from robomutual.serving.config import ServeConfig
from robomutual.serving.protocol import (
    BAD_REQUEST,
    KEYS,
    OVERLOADED,
    PROTOCOL_VERSION,
    SERVER_ERROR,
    Request,
    RequestError,
    parse_request,
)
from robomutual.serving.spec import Engine
from robomutual.serving.wire import packb, unpack_request

log = logging.getLogger(__name__)
# a connection counts as a client that may send soon for this long after its last request (a robot asks for a chunk
# every chunk of control steps: 0.6 s at 10 Hz with chunks of 6)
ACTIVE_WINDOW_S = 2.0
# frames above this size are decoded off the event loop (two 224 x 224 RGB views are 0.3 MB and decode inline, in
# well under a millisecond; 640 x 480 ones are 1.8 MB); the thread handoff would cost a small frame more than decoding
INLINE_DECODE_BYTES = 1024 * 1024
# A host's unread keys are logged at most once in this many seconds (per set of keys), however often it reconnects.
UNREAD_LOG_INTERVAL_S = 60.0


def _json_response(status: int, body: dict[str, Any]) -> Response:
    data = (json.dumps(body, indent=2) + "\n").encode()
    status_ = HTTPStatus(status)
    headers = Headers([("Content-Type", "application/json"), ("Content-Length", str(len(data))),
                       ("Connection", "close")])
    return Response(status_.value, status_.phrase, headers, data)


def _server_error(what: str, exc: Exception) -> str:
    """A short reply for a failure on the server's side; the traceback goes to the log only (it names files and
    code the client has no business seeing), under a reference the reply quotes."""
    reference = secrets.token_hex(4)
    log.error("%s [error %s]\n%s", what, reference, "".join(traceback.format_exception(exc)))
    return SERVER_ERROR + f"{type(exc).__name__}: {_close_reason(str(exc))} [error {reference}: the traceback is in " \
                          "the server's log]"


def _peer(connection: ServerConnection) -> str:
    address = connection.remote_address
    return f"{address[0]}:{address[1]}" if address else "an unknown address"


def _close_reason(text: str) -> str:
    """A close frame's reason holds at most 123 bytes of UTF-8."""
    data = text.encode()
    return text if len(data) <= 123 else data[:120].decode(errors="ignore") + "..."


@dataclass
class _Pending:
    """A connection's request in flight (its job and the future its handler awaits), and what the connection's
    handler and watcher share."""

    job: Job | None = None
    reply: asyncio.Future | None = None
    closed: bool = False  # the client left (set by the connection's watcher)
    told_unread: bool = False  # its unread keys were considered for the log (a robot sends them every step)


def _settle(reply: asyncio.Future, future: Future) -> None:
    """On the event loop: hand the finished job's future to the handler that awaits it."""
    if not reply.done():
        reply.set_result(future)


class PolicyServer:
    """The WebSocket front of an ``Engine``: handshake checks, HTTP probes, one request/reply per frame."""

    def __init__(self, engine: Engine, cfg: ServeConfig) -> None:
        self.engine, self.cfg = engine, cfg
        # connections admitted at the handshake whose handler has not started yet, and handlers running: a
        # connection is counted from the handshake check on (see _admit)
        self._handshaking: set[ServerConnection] = set()
        self._handlers = 0
        self._handshake_ends: set[asyncio.Future] = set()  # (tasks are weakly held by the loop)
        self.in_flight = 0  # requests being answered (parsed, queued or running)
        # (peer host, unread keys) -> when they were last logged: a client that reconnects every step is told once
        # per UNREAD_LOG_INTERVAL_S, not once per connection
        self._unread_logged: dict[tuple[str, tuple[str, ...]], float] = {}
        self._decoder = ThreadPoolExecutor(max_workers=1, thread_name_prefix="robomutual-decode")
        self.draining = False  # a stop signal came: finish what is in flight, accept nothing new
        self.ready = asyncio.Event()  # the model loaded and ran once
        self._settled = asyncio.Event()  # loading ended (ready or failed) or the server is stopping
        self.load_error: BaseException | None = None
        # connection -> when it last sent a request (time.monotonic); written on the event loop, read by the
        # inference thread under the lock
        self._last_request: dict[int, float] = {}
        self._activity = threading.Lock()
        self.batcher = Batcher(engine.run_batch, cfg.max_batch, cfg.max_wait_ms, cfg.max_queue,
                               active_clients=self.active_clients, initializer=engine.load)
        self._metadata: dict[str, Any] | None = None
        self.port: int | None = None

    @property
    def connections(self) -> int:
        """Connections counted against --max_connections: admitted at the handshake, not yet ended."""
        return len(self._handshaking) + self._handlers

    def _admit(self, connection: ServerConnection) -> None:
        """Count a connection at the handshake check itself, in the same step: counted only once its handler started,
        every handshake that arrived before would pass the check against the same count, and simultaneous
        handshakes could open more than --max_connections. A handshake that then fails (no WebSocket upgrade, the
        client gone) never gets a handler: its count ends when its connection closes."""
        self._handshaking.add(connection)
        ended = asyncio.ensure_future(connection.wait_closed())
        self._handshake_ends.add(ended)

        def release(_: asyncio.Future) -> None:
            self._handshake_ends.discard(ended)
            self._handshaking.discard(connection)  # (a no-op once its handler took the count over)

        ended.add_done_callback(release)

    def active_clients(self) -> int:
        """Connections that sent a request in the last ACTIVE_WINDOW_S: the ones a batch may wait for. (An idle
        connection, a dashboard or a robot between episodes, must not make every other request wait max_wait_ms.)"""
        since = time.monotonic() - ACTIVE_WINDOW_S
        with self._activity:
            return sum(1 for t in self._last_request.values() if t >= since)

    def _mark_request(self, ws: ServerConnection) -> None:
        with self._activity:
            self._last_request[id(ws)] = time.monotonic()

    def metadata(self) -> dict[str, Any]:
        if self._metadata is None:
            self._metadata = {
                "protocol": "openpi-msgpack-numpy", "protocol_version": PROTOCOL_VERSION,
                "robomutual_version": robomutual.__version__, **self.engine.metadata(),
                "server": {"max_batch": self.cfg.max_batch, "max_wait_ms": self.cfg.max_wait_ms,
                           "max_queue": self.cfg.max_queue, "max_message_bytes": self.max_size,
                           "token_required": self.cfg.token is not None},
            }
        return self._metadata

    @property
    def max_size(self) -> int:
        return int(self.cfg.max_message_mb * 2**20)

    def _load_failure(self) -> str:
        exc = self.load_error
        return f"the policy failed to load: {type(exc).__name__}: {exc}"

    def _authorized(self, request: HttpRequest) -> bool:
        if self.cfg.token is None:
            return True
        given = request.headers.get_all("Authorization")  # (get() raises on a repeated header)
        return len(given) == 1 and hmac.compare_digest(given[0].encode(), f"Api-Key {self.cfg.token}".encode())

    def _process_request(self, connection: ServerConnection, request: HttpRequest) -> Response | None:
        path = request.path.split("?", 1)[0]
        if path == "/healthz":  # probes carry no token: they reveal nothing about the policy
            return connection.respond(HTTPStatus.OK, "ok\n")
        if path == "/readyz":
            if self.draining:
                return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "draining: the server is stopping\n")
            if self.ready.is_set() and not self.batcher.alive:
                return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "failed: the inference thread died\n")
            if self.ready.is_set():
                return connection.respond(HTTPStatus.OK, "ready\n")
            if self.load_error is not None:
                return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "failed: the policy did not load\n")
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "loading\n")
        if self.draining:
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "the server is stopping\n")
        if self.connections >= self.cfg.max_connections:
            log.warning("refused %s from %s: %d connections are open (--max_connections)", request.path,
                        _peer(connection), self.connections)
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, f"the server has its {self.cfg.max_connections} "
                                      "connections (--max_connections): try again later\n")
        origins = request.headers.get_all("Origin")
        if origins and (len(origins) > 1 or origins[0] not in self.cfg.origins):
            log.warning("refused %s from %s: browser origin %r is not in --allowed_origins", request.path,
                        _peer(connection), origins[0][:100])
            return connection.respond(HTTPStatus.FORBIDDEN, "browser origins are refused unless listed in "
                                      "--allowed_origins (robot clients send no Origin header)\n")
        if not self._authorized(request):
            # logged without what the client sent: a near-miss token must not reach the log
            log.warning("refused %s from %s: missing, repeated or wrong Authorization header", request.path,
                        _peer(connection))
            return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong token: send the header "
                                      "`Authorization: Api-Key <token>` with the server's --token\n")
        if path == "/metadata":
            if not self.ready.is_set():
                return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "loading\n")
            return _json_response(200, self.metadata())
        self._admit(connection)  # in the step that checked the limit: no other handshake runs in between
        return None  # the WebSocket handshake goes on (a plain GET elsewhere gets websockets' 426)

    async def _reply(self, ws: ServerConnection, session: Any, frame: bytes | str,
                     pending: _Pending) -> bytes | str | None:
        """The reply frame; None if the client left before its reply was ready. Never raises: a bug answers
        a SERVER_ERROR text frame and the connection goes on."""
        if self.draining:
            return OVERLOADED + "the server is stopping; connect again (to its replacement) and resend"
        self.in_flight += 1
        try:
            return await self._answer(ws, session, frame, pending)
        except Exception as exc:
            return _server_error("request failed", exc)
        finally:
            self.in_flight -= 1

    def _parse(self, frame: bytes) -> Request:
        msg, skipped = unpack_request(frame, KEYS)  # the values of other keys are skipped undecoded
        return parse_request(msg, self.engine.state_dim, self.engine.wrist_view, ignored=skipped)

    def _tell_unread(self, ws: ServerConnection, request: Request, pending: _Pending) -> None:
        """Log the keys the server does not read: at a connection's first request that has them, unless the same
        host sent the same keys in the last UNREAD_LOG_INTERVAL_S (openpi's server ignores them silently; a log
        line shows an operator a misspelt key that a request with every needed key would otherwise hide)."""
        if request.ignored and not pending.told_unread:
            pending.told_unread = True
            address = ws.remote_address
            told = (str(address[0]) if address else "", request.ignored)
            now = time.monotonic()
            if now - self._unread_logged.get(told, -math.inf) < UNREAD_LOG_INTERVAL_S:
                return
            if len(self._unread_logged) >= 1024:  # many hosts or key sets: forget the old ones, never grow unbounded
                self._unread_logged.clear()
            self._unread_logged[told] = now
            names = ", ".join(short_repr(k) for k in request.ignored[:16])
            log.warning("%s sends key(s) the policy does not read, ignored: %s%s", _peer(ws), names,
                        f" and {len(request.ignored) - 16} more" if len(request.ignored) > 16 else "")

    async def _answer(self, ws: ServerConnection, session: Any, frame: bytes | str,
                      pending: _Pending) -> bytes | str | None:
        if isinstance(frame, str):
            return BAD_REQUEST + "requests are binary msgpack frames; this was a text frame"
        loop = asyncio.get_running_loop()
        try:
            if len(frame) > INLINE_DECODE_BYTES:  # large frames decode on a thread: the loop keeps answering
                request = await loop.run_in_executor(self._decoder, self._parse, frame)
            else:  # (a thread handoff would cost a small frame more than its decoding)
                request = self._parse(frame)
        except InputError as exc:
            return BAD_REQUEST + str(exc)
        self._tell_unread(ws, request, pending)
        reply: asyncio.Future[Future | None] = loop.create_future()

        def done(future: Future) -> None:  # on the worker thread
            with contextlib.suppress(RuntimeError):  # the loop is gone: the server stopped
                loop.call_soon_threadsafe(_settle, reply, future)

        if pending.closed:  # the client left while its frame was decoded off the loop
            return None
        try:
            # submitting is the last step before awaiting: the sooner the event loop sleeps, the sooner the
            # worker thread gets the GIL (each thread handoff is most of an echo request's server time)
            job = self.batcher.submit(session, request, on_done=done)
        except Overloaded as exc:
            return OVERLOADED + str(exc)
        pending.job, pending.reply = job, reply
        try:
            future = await reply  # set by `done`, or to None by the connection's watcher when the client left
        finally:
            pending.job = pending.reply = None
        if future is None:  # a queued job is skipped by the worker, a running one finishes
            return None
        try:
            result = future.result()
        except RequestError as exc:
            return BAD_REQUEST + str(exc)
        except Exception as exc:
            return _server_error("inference failed for one request", exc)
        timing = {"infer_ms": 1000 * (job.finished_at - job.started_at),
                  "queue_ms": 1000 * (job.started_at - job.queued_at), "batch_size": job.batch_size}
        return packb({"actions": result.actions, "server_timing": timing, "prompt_cached": result.prompt_cached})

    @staticmethod
    async def _watch(ws: ServerConnection, pending: _Pending) -> None:
        """One per connection: when the client leaves, cancel its job (if still queued) and wake its handler.
        (A watcher per request would cost a task per request on the hot path.)"""
        await ws.wait_closed()
        pending.closed = True  # a request still decoding is then never submitted
        if pending.job is not None:
            pending.job.future.cancel()
        if pending.reply is not None and not pending.reply.done():
            pending.reply.set_result(None)

    async def _handle(self, ws: ServerConnection) -> None:
        self._handshaking.discard(ws)  # the handler holds the connection's count from here until it returns
        self._handlers += 1
        watcher: asyncio.Future | None = None
        try:
            await self._settled.wait()
            if self.load_error is not None:
                await ws.close(CloseCode.INTERNAL_ERROR, _close_reason(self._load_failure()))
                return
            if not self.ready.is_set():
                await ws.close(CloseCode.GOING_AWAY, "the server stopped before the policy loaded")
                return
            session = self.engine.new_session()
            pending = _Pending()
            watcher = asyncio.ensure_future(self._watch(ws, pending))
            await ws.send(packb(self.metadata()))
            async for frame in ws:
                self._mark_request(ws)
                reply = await self._reply(ws, session, frame, pending)
                if reply is None:
                    return
                await ws.send(reply)
        except ConnectionClosed:
            pass  # the client left (or sent a frame over --max_message_mb: websockets closed with 1009)
        finally:
            if watcher is not None:
                watcher.cancel()
            with self._activity:
                self._last_request.pop(id(ws), None)
            self._handlers -= 1

    async def _drain(self, timeout: float = 5.0) -> None:
        """Give the handlers that waited for the model the time to close their connections themselves."""
        deadline = time.monotonic() + timeout
        while self.connections and time.monotonic() < deadline:
            await asyncio.sleep(0.01)

    async def run(self, stop: asyncio.Event | None = None, announce: bool = True,
                  on_ready: Callable[[], None] | None = None) -> None:
        """Serve until ``stop`` is set (SIGINT / SIGTERM set it in the main thread); raises the load's error
        if the model fails to load. Stopping while the model loads returns at once."""
        stop = stop or asyncio.Event()
        self._force_stop = asyncio.Event()
        loop = asyncio.get_running_loop()

        def on_signal() -> None:  # the first signal drains, a second one skips the drain
            (self._force_stop if stop.is_set() else stop).set()

        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError):  # not on Windows / not the main thread
                loop.add_signal_handler(sig, on_signal)
        stopping = asyncio.ensure_future(stop.wait())
        try:
            # max_queue: frames buffered per connection before reading stops (websockets' default 16 x max_size)
            async with ws_serve(self._handle, self.cfg.host, self.cfg.port, compression=None, max_queue=4,
                                max_size=self.max_size, process_request=self._process_request) as server:
                self.port = server.sockets[0].getsockname()[1]
                try:
                    await self._serve(stopping, announce, on_ready)
                finally:  # before the server closes: handlers still waiting for the model close (1001) and end
                    self._settled.set()
        finally:
            stopping.cancel()
            self._decoder.shutdown(wait=False, cancel_futures=True)
            # a worker still loading, or still running after a second signal, is not waited for (a daemon thread)
            self.batcher.stop(timeout=10.0 if self.batcher.loaded.is_set() and not self._force_stop.is_set() else 0.0)

    async def _serve(self, stopping: asyncio.Future, announce: bool, on_ready: Callable[[], None] | None) -> None:
        loop = asyncio.get_running_loop()
        loaded: asyncio.Future[BaseException | None] = loop.create_future()

        def on_loaded(error: BaseException | None) -> None:  # on the worker thread
            def settle() -> None:
                if not loaded.done():
                    loaded.set_result(error)

            with contextlib.suppress(RuntimeError):  # the loop is gone: the server stopped while loading
                loop.call_soon_threadsafe(settle)

        if announce:
            print(f"robomutual serve: listening on ws://{self.cfg.host}:{self.port} (loading the policy)", flush=True)
        start = time.perf_counter()
        self.batcher.start(on_loaded)
        await asyncio.wait({loaded, stopping}, return_when=asyncio.FIRST_COMPLETED)
        if not loaded.done():
            if announce:
                print("robomutual serve: stopped while the policy was loading", flush=True)
            return
        error = loaded.result()
        if error is not None:
            self.load_error = error
            self._settled.set()
            await self._drain()  # the waiting handlers close with 1011 and the reason
            raise error
        self.ready.set()
        self._settled.set()
        if on_ready is not None:
            on_ready()
        if announce:
            print(f"robomutual serve: ready after {time.perf_counter() - start:.1f} s: "
                  f"{json.dumps(self.metadata().get('policy', {}))}", flush=True)
        await stopping
        await self._drain_requests(announce)

    async def _drain_requests(self, announce: bool) -> None:
        """After a stop signal: readiness off, nothing new accepted, requests in flight finish within drain_s
        (or until a second signal); the connections then close with 1001 as the server shuts down."""
        self.draining = True
        self.ready.clear()
        if announce and self.in_flight:
            print(f"robomutual serve: stopping; {self.in_flight} request(s) in flight get {self.cfg.drain_s:.0f} s",
                  flush=True)
        deadline = time.monotonic() + self.cfg.drain_s
        while self.in_flight and time.monotonic() < deadline and not self._force_stop.is_set():
            await asyncio.sleep(0.01)
        if self.in_flight:
            log.warning("stopping with %d request(s) unanswered (drain_s=%.1f%s)", self.in_flight, self.cfg.drain_s,
                        ", second signal" if self._force_stop.is_set() else "")
            self._force_stop.set()  # nothing more is waited for: not the worker's batch either
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):  # from here a further signal acts at once (its default)
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(sig)
