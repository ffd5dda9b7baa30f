"""The server under many connections at once (issue 42): the connection limit under simultaneous handshakes, and a
bounded load of 64 connections (busy, idle, slow and leaving ones) on loopback in which no request is lost or
answered twice, each answer is its own request's, and the server's memory stays bounded."""

from __future__ import annotations

import asyncio
import random
import re
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("websockets", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")
pytest.importorskip("msgpack", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")

from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from robomutual.serving.protocol import build_request
from robomutual.serving.server import PolicyServer
from robomutual.serving.stubs import StubEngine
from robomutual.serving.wire import packb, unpackb
from tests.serving.conftest import InProcessServer, Worker, stub_server

STATE_DIM = 10  # the stub's: its actions repeat the state, so a reply names the request it answers


def _request(tag: float) -> bytes:
    state = np.zeros(STATE_DIM, np.float32)
    state[0] = tag  # an integer below 2**24: exact in float32
    obs = {"agentview": np.zeros((8, 8, 3), np.uint8), "wrist": np.zeros((8, 8, 3), np.uint8), "state": state}
    return packb(build_request(obs, "go"))


def _connect(url: str) -> ClientConnection:
    ws = connect(url, compression=None, max_size=None, open_timeout=30, legacy=True)
    assert "protocol_version" in unpackb(ws.recv(timeout=30))  # the metadata
    return ws


def _connect_when_free(url: str, timeout: float = 20.0) -> ClientConnection:
    """A connection, once the server has a free slot: a client's close returns when the close handshake is done,
    a moment before the server's handler has ended and given the slot back."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return _connect(url)
        except InvalidStatus as exc:
            assert exc.response.status_code == 503 and time.monotonic() < deadline, "a slot never came back"
            time.sleep(0.05)


def _try_connect(url: str) -> ClientConnection | int:
    """A connection, or the HTTP status that refused it."""
    try:
        return connect(url, compression=None, open_timeout=30, legacy=True)
    except InvalidStatus as exc:
        return exc.response.status_code


def _at_once(url: str, n: int) -> list[ClientConnection | int]:
    barrier = threading.Barrier(n, timeout=30)

    def one():
        barrier.wait()
        return _try_connect(url)

    workers = [Worker(one) for _ in range(n)]
    for w in workers:
        w.start()
    return [w.result(60) for w in workers]


def _admitted_at_once(url: str, n: int) -> int:
    """How many of ``n`` simultaneous handshakes the server admits (the admitted ones are closed again)."""
    results = _at_once(url, n)
    opened = [r for r in results if not isinstance(r, int)]
    for ws in opened:
        ws.close()
    return len(opened)


class LateHandler(PolicyServer):
    """A server whose handlers start a while after their handshake: websockets may await between the two (flow
    control on the handshake's response; other versions' hooks), and the limit must hold however late they start."""

    async def _handle(self, ws):
        await asyncio.sleep(0.3)
        await super()._handle(ws)


def _wait_for(condition, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


@pytest.mark.parametrize("server_cls", [PolicyServer, LateHandler])
def test_simultaneous_handshakes_never_open_more_than_max_connections(server_cls):
    server = InProcessServer(StubEngine(), server_cls=server_cls, max_connections=4)
    try:
        results = _at_once(server.url, 16)
        opened = [r for r in results if not isinstance(r, int)]
        assert len(opened) == 4 and sorted(r for r in results if isinstance(r, int)) == [503] * 12
        for i, ws in enumerate(opened):  # each admitted connection is served
            unpackb(ws.recv(timeout=10))
            ws.send(_request(i))
            assert unpackb(ws.recv(timeout=10))["actions"][0, 0] == i
        for ws in opened:
            ws.close()
        _wait_for(lambda: server.server.connections == 0)
        assert _admitted_at_once(server.url, 6) == 4  # the slots are free again, and still four of them
    finally:
        server.stop()
    assert server.error is None


def _raw_http(port: int, request: bytes, read: bool) -> None:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(request)
        if read:
            sock.recv(4096)


def test_handshakes_that_fail_after_the_check_give_their_slot_back():
    server = InProcessServer(StubEngine(), max_connections=2)
    port = server.server.port
    upgrade = (f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n").encode()
    try:
        for _ in range(4):
            _raw_http(port, f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode(), read=True)  # no upgrade: 426
            _raw_http(port, upgrade.replace(b"13", b"99"), read=True)  # a version websockets refuses
            _raw_http(port, upgrade, read=False)  # admitted, then gone before its handler ran
        _wait_for(lambda: server.server.connections == 0)
        assert _admitted_at_once(server.url, 3) == 2  # both slots are there
    finally:
        server.stop()
    assert server.error is None


# --- 64 connections ---------------------------------------------------------------------------------------------
BUSY, IDLE, SLOW, LEAVING = 40, 8, 8, 8  # 64 connections at once (the default --max_connections)
BUSY_REQUESTS, SLOW_REQUESTS, LEAVES = 12, 3, 4


class Ledger:
    """What the clients sent and were answered, by request tag (state[0]; from ``base`` on: one round's own)."""

    def __init__(self, base: int) -> None:
        self.base = base
        self.lock = threading.Lock()
        self.sent: list[int] = []
        self.answered: list[int] = []
        self.abandoned: list[int] = []  # sent by a client that left before its reply

    def add(self, name: str, tag: int) -> None:
        with self.lock:
            getattr(self, name).append(tag)


def _ask(ws: ClientConnection, tag: int, ledger: Ledger, read_after: float = 0.0) -> None:
    tag += ledger.base
    ledger.add("sent", tag)
    ws.send(_request(tag))
    time.sleep(read_after)  # a slow client: its reply waits in the socket
    reply = ws.recv(timeout=30)
    assert not isinstance(reply, str), reply  # no refusal, no "overloaded": the queue holds every connection's request
    assert unpackb(reply)["actions"][0, 0] == tag, "an answer to another request"
    ledger.add("answered", tag)


def _no_more_frames(ws: ClientConnection) -> None:
    """Nothing after the last answer: no request was answered twice."""
    with pytest.raises(TimeoutError):
        ws.recv(timeout=0.2)
    ws.close()


def _busy(url, c, ledger, start, idle_may_go):
    ws = _connect(url)
    start.wait()
    for i in range(BUSY_REQUESTS):
        _ask(ws, 100_000 + 100 * c + i, ledger)
    _no_more_frames(ws)


def _idle(url, c, ledger, start, idle_may_go):
    ws = _connect(url)
    start.wait()
    assert idle_may_go.wait(60)  # connected all along, silent until the busy ones are done
    _ask(ws, 200_000 + c, ledger)
    _no_more_frames(ws)


def _slow(url, c, ledger, start, idle_may_go):
    ws = _connect(url)
    start.wait()
    for i in range(SLOW_REQUESTS):
        _ask(ws, 300_000 + 100 * c + i, ledger, read_after=0.3)
        time.sleep(0.2)
    _no_more_frames(ws)


def _leaving(url, c, ledger, start, idle_may_go):
    """Sends a request and drops the connection while it is queued or running (the socket shut, no close frame),
    then comes back, as a robot that crashed and restarted."""
    rng = random.Random(c)
    ws = _connect(url)
    start.wait()
    for i in range(LEAVES):
        tag = ledger.base + 400_000 + 100 * c + i
        ledger.add("abandoned", tag)
        ws.send(_request(tag))
        time.sleep(rng.uniform(0.0, 0.05))
        ws.socket.shutdown(socket.SHUT_RDWR)
        ws.close()
        ws = _connect_when_free(url)  # its slot comes back once the server saw the connection go
    _ask(ws, 400_000 + 100 * c + LEAVES, ledger)  # and is served on its new connection
    _no_more_frames(ws)


def _rss_kb(pid: int, field: str = "VmRSS") -> int:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(rf"^{field}:\s+(\d+) kB", status, re.M).group(1))


def _round(url: str, base: int) -> Ledger:
    ledger = Ledger(base)
    start, idle_may_go = threading.Barrier(BUSY + IDLE + SLOW + LEAVING, timeout=60), threading.Event()
    roles = [(_busy, BUSY), (_idle, IDLE), (_slow, SLOW), (_leaving, LEAVING)]
    workers = [Worker(role, url, c, ledger, start, idle_may_go) for role, n in roles for c in range(n)]
    for w in workers:
        w.start()
    for w in workers[:BUSY]:
        w.result(120)
    idle_may_go.set()
    for w in workers[BUSY:]:
        w.result(120)
    return ledger


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="reads the server's memory from /proc (Linux)")
def test_64_connections_busy_idle_slow_and_leaving():
    server = stub_server("--delay_ms=20", "--max_batch=16", "--max_queue=128", "--log_batches").wait_ready()
    try:
        started = time.monotonic()
        _round(server.url, 0)  # warms the server up: its memory is measured from here
        before = _rss_kb(server.proc.pid)
        ledger = _round(server.url, 1_000_000)
        after = _rss_kb(server.proc.pid)
        assert time.monotonic() - started < 90
        answered = set(ledger.answered)
        assert len(ledger.answered) == len(answered) == len(ledger.sent)  # every request answered, once
        assert len(answered) == BUSY * BUSY_REQUESTS + IDLE + SLOW * SLOW_REQUESTS + LEAVING
        # every connection slot came back: 64 open at once again, and the 65th refused
        fresh = [_connect_when_free(server.url) for _ in range(64)]
        assert _try_connect(server.url) == 503
        for ws in fresh:
            ws.close()
    finally:
        server.stop()
    # what ran, from the batches the stub printed: each answered request once, a left one at most once
    ran = [int(float(v)) for line in server.final_log() if line.startswith("stub: batch")
           for v in re.findall(r"[-\d.e+]+", line.split("batch", 1)[1])]
    counts: dict[int, int] = {}
    for tag in ran:
        counts[tag] = counts.get(tag, 0) + 1
    assert all(counts.get(tag, 0) == 1 for tag in answered), "an answered request ran twice (or never)"
    assert all(counts.get(tag, 0) <= 1 for tag in ledger.abandoned), "a request of a client that left ran twice"
    # memory: a second round of the same load adds little (frames are 4 x 8 MB at most per connection, never kept)
    assert after - before < 16_000, f"the server grew by {(after - before) / 1024:.0f} MB in a round"
