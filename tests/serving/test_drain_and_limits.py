"""What the server promises when it stops, when its inference thread dies, about its token, and about its queue
(issue 42): each was implemented before it was tested."""

from __future__ import annotations

import json
import signal
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

pytest.importorskip("websockets", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")
pytest.importorskip("msgpack", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from robomutual.serving.protocol import OVERLOADED, SERVER_ERROR, build_request
from robomutual.serving.stubs import StubEngine
from robomutual.serving.wire import packb, unpackb
from tests.serving.conftest import GatedEngine, InProcessServer, stub_server


def _frame(tag: float) -> bytes:
    state = np.zeros(10, np.float32)
    state[0] = tag
    obs = {"agentview": np.zeros((8, 8, 3), np.uint8), "wrist": np.zeros((8, 8, 3), np.uint8), "state": state}
    return packb(build_request(obs, "go"))


def _connect(url: str) -> ClientConnection:
    ws = connect(url, compression=None, max_size=None, open_timeout=30, legacy=True)
    unpackb(ws.recv(timeout=30))  # the metadata
    return ws


def _answer(ws: ClientConnection, timeout: float = 30.0) -> float:
    reply = ws.recv(timeout=timeout)
    assert not isinstance(reply, str), reply
    return float(unpackb(reply)["actions"][0, 0])


def _get(url: str, path: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(url.replace("ws://", "http://") + path, timeout=10) as response:
            return response.status, response.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode()


def _until(condition, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_sigterm_answers_every_queued_request_then_closes_with_1001():
    # one request at a time, 1.5 s each: at the signal one runs and two wait in the queue
    server = stub_server("--delay_ms=1500", "--max_batch=1", "--drain_s=30", "--log_batches").wait_ready()
    clients = []
    try:
        clients = [_connect(server.url) for _ in range(3)]
        for tag, ws in enumerate(clients, start=1):
            ws.send(_frame(tag))
        server.wait_for_line(r"stub: batch \[1\.0\]")
        time.sleep(0.5)  # (the other two were sent with the first: they are parsed and queued by now)
        server.proc.send_signal(signal.SIGTERM)
        assert _answer(clients[0]) == 1.0
        clients[0].send(_frame(9))  # a request after the signal: refused, the connection still open
        late = clients[0].recv(timeout=30)
        assert isinstance(late, str) and late.startswith(OVERLOADED) and "stopping" in late
        assert [_answer(ws) for ws in clients[1:]] == [2.0, 3.0]  # each queued request answered, its own
        for ws in clients:  # then every connection closes with 1001 (going away)
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=30)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
        assert server.proc.wait(timeout=30) == 0
    finally:
        for ws in clients:
            ws.close()
        server.stop()
    log = server.final_log()
    assert any("3 request(s) in flight get 30 s" in line for line in log), "".join(log)
    batches = [line.strip() for line in log if line.startswith("stub: batch")]
    assert batches == ["stub: batch [1.0]", "stub: batch [2.0]", "stub: batch [3.0]"]  # the refused one never ran


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the thread dies, as meant
def test_readyz_turns_503_at_the_server_when_the_inference_thread_dies():
    class Dies(StubEngine):
        def run_batch(self, jobs):
            if any(job.request.state[0] == 13 for job in jobs):
                raise SystemExit("a BaseException escapes the batch path")  # (an Exception fails only its batch)
            return super().run_batch(jobs)

    server = InProcessServer(Dies())
    try:
        assert _get(server.url, "/readyz") == (200, "ready\n")
        ws = _connect(server.url)
        ws.send(_frame(13))
        reply = ws.recv(timeout=30)
        assert reply.startswith(SERVER_ERROR) and "inference thread died" in reply
        status, body = _get(server.url, "/readyz")
        assert status == 503 and "the inference thread died" in body  # a load balancer stops sending here
        assert _get(server.url, "/healthz")[0] == 200  # the process is up (its log says why it is not ready)
        ws.send(_frame(1))  # later requests are answered, not left waiting for a worker that is gone
        reply = ws.recv(timeout=30)
        assert reply.startswith(SERVER_ERROR) and "not running" in reply and "restart the server" in reply
        ws.close()
    finally:
        server.stop()


@pytest.mark.parametrize("source", ["flag", "file", "environment"])
def test_the_token_is_redacted_from_the_saved_config_but_still_checked(source, tmp_path, monkeypatch):
    import robomutual.serving.engine as engine_module
    from robomutual.serving.cli import ServeConfig, serve
    from robomutual.serving.server import PolicyServer

    secret = "s3cret-7f1c"
    flags = {"flag": {"token": secret}, "file": {"token_file": str(tmp_path / "token")}, "environment": {}}[source]
    (tmp_path / "token").write_text(secret + "\n")
    monkeypatch.delenv("ROBOMUTUAL_TOKEN", raising=False)
    if source == "environment":
        monkeypatch.setenv("ROBOMUTUAL_TOKEN", secret)
    monkeypatch.setattr(engine_module, "PolicyEngine", lambda *args, **kwargs: StubEngine())  # no model to load
    served = {}

    async def run(self, stop=None, announce=True, on_ready=None):  # the server as far as it is ready, then stopped
        served["token"] = self.cfg.token
        on_ready()

    monkeypatch.setattr(PolicyServer, "run", run)
    out = tmp_path / "run"
    serve(ServeConfig(policy="unused", host="0.0.0.0", port=0, output_dir=str(out), **flags))
    assert served["token"] == secret  # the server itself checks the real token
    saved = json.loads((out / "config.json").read_text())
    assert saved["config"]["token"] == "<redacted>"
    files = sorted(p for p in out.rglob("*") if p.is_file())
    assert {p.name for p in files} == {"config.json", "metadata.json"}
    for path in files:
        assert secret not in path.read_text(), path
    assert json.loads((out / "metadata.json").read_text())["server"]["token_required"] is True


def test_max_queue_requests_wait_and_the_next_is_answered_overloaded_at_once():
    class Gated(GatedEngine, StubEngine):
        pass

    engine = Gated()
    gate = engine.gate
    server = InProcessServer(engine, max_batch=1, max_queue=3)
    clients = []
    try:
        clients = [_connect(server.url) for _ in range(6)]
        assert clients and server.server.metadata()["server"]["max_queue"] == 3
        clients[0].send(_frame(0))
        _until(lambda: engine.batches == [[0.0]])  # it runs, held at the gate
        for tag, ws in enumerate(clients[1:4], start=1):
            ws.send(_frame(tag))
            _until(lambda tag=tag: server.server.batcher.queue.qsize() == tag)  # exactly --max_queue wait
        for ws in clients[4:]:
            started = time.monotonic()
            ws.send(_frame(99))
            reply = ws.recv(timeout=10)
            assert reply.startswith(OVERLOADED) and "queue of 3 requests is full" in reply and "--max_queue" in reply
            assert time.monotonic() - started < 5  # answered at once, not after the queue drained
        gate.set()
        assert [_answer(ws) for ws in clients[:4]] == [0.0, 1.0, 2.0, 3.0]
        assert engine.batches == [[0.0], [1.0], [2.0], [3.0]]  # in order; the overloaded ones never ran
        clients[4].send(_frame(5))  # with room again, the refused client is served
        assert _answer(clients[4]) == 5.0
    finally:
        gate.set()
        for ws in clients:
            ws.close()
        server.stop()
    assert server.error is None
