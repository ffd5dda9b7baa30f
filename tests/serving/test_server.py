"""The server as robots meet it: a real process (or, to look inside, a thread), real sockets on loopback."""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import pytest

pytest.importorskip("websockets", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")
pytest.importorskip("msgpack", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")

import msgpack
from websockets.exceptions import ConnectionClosedError, InvalidStatus
from websockets.sync.client import connect

from robomutual.errors import InputError
from robomutual.policy.inference import Policy, TextPrompt, VisualPrompt
from robomutual.serving import (
    GoalImage,
    PolicyClient,
    RequestRejected,
    ServerChanged,
    ServerFailed,
    ServerOverloaded,
    Unauthorized,
)
from robomutual.serving.cli import ServeConfig
from robomutual.serving.protocol import build_request
from robomutual.serving.remote import RemotePolicy
from robomutual.serving.stubs import StubEngine
from robomutual.serving.wire import packb, unpackb
from tests.serving.conftest import (
    GatedEngine,
    InProcessServer,
    ServerProcess,
    Worker,
    observation,
    policy_server,
    stub_server,
)


def _stub_obs(state0: float = 0.0) -> dict[str, np.ndarray]:
    state = np.zeros(10, np.float32)
    state[0] = state0
    return {"agentview": np.zeros((8, 8, 3), np.uint8), "wrist": np.zeros((8, 8, 3), np.uint8), "state": state}


@pytest.fixture(scope="module")
def served(tiny_checkpoint, tmp_path_factory):
    server = policy_server(tiny_checkpoint, tmp_path_factory.mktemp("serve")).wait_ready()
    yield server
    server.stop()


def _episode(policy, prompt, steps=6, start_seed=100):
    policy.reset()
    return [policy.select_action(observation(start_seed + t), prompt) for t in range(steps)]


@pytest.mark.parametrize("execution", ["ensemble", "receding"])
def test_text_visual_and_goal_image_prompts_act_as_policy_select_action(served, tiny_checkpoint, execution):
    local = Policy.from_pretrained(tiny_checkpoint, execution=execution)
    remote = RemotePolicy(PolicyClient(served.url), execution=execution)
    first = observation(100)["agentview"]
    goal = observation(7)["agentview"]
    prompts = [(TextPrompt("move the square to the left"),) * 2,
               (VisualPrompt(observation(5)["agentview"], goal),) * 2,
               # a goal picture alone: the start frame is the episode's first observation
               (GoalImage(goal), VisualPrompt(first, goal))]
    episodes = []
    for remote_prompt, local_prompt in prompts:
        for _ in range(2):  # the second episode replays the first: reset re-seeds on both sides
            got = _episode(remote, remote_prompt)
            want = _episode(local, local_prompt)
            for t, (g, w) in enumerate(zip(got, want, strict=True)):
                assert np.array_equal(g, w), (remote_prompt, t)
        episodes.append(got)
    # the prompt changes the actions (so equal actions above are not equal by accident)
    assert not np.allclose(episodes[0][0], episodes[1][0], atol=1e-4)
    remote.close()


def test_metadata_and_the_prompt_cache(served):
    with PolicyClient(served.url) as client:
        meta = client.metadata
        assert meta["protocol_version"] == 1 and meta["action"]["dim"] == 4 and meta["action"]["chunk"] == 4
        assert meta["observation"]["state"]["shape"] == [4] and set(meta["prompt_kinds"]) == {"text", "visual",
                                                                                               "goal_image"}
        assert len(meta["policy"]["checkpoint_id"]) == 16 and meta["policy"]["encoder"]["dim"] > 0
        status, body = served.get("/metadata")
        assert status == 200 and '"checkpoint_id"' in body
        first = client.infer(observation(0), "a prompt only this test sends")
        second = client.infer(observation(1), "a prompt only this test sends")
        assert not first["prompt_cached"] and second["prompt_cached"]
        assert first["actions"].dtype == np.float32 and first["actions"].shape == (4, 4)
        assert first["server_timing"]["batch_size"] == 1 and first["server_timing"]["infer_ms"] > 0


def _raw(url):
    ws = connect(url, compression=None, max_size=None, legacy=True)
    unpackb(ws.recv(timeout=10))  # metadata
    return ws


def _plain_request():
    """A good request as msgpack-ready plain values (arrays as openpi's dicts)."""
    return {k: ({b"__ndarray__": True, b"data": v.tobytes(), b"dtype": v.dtype.str, b"shape": list(v.shape)}
                if isinstance(v, np.ndarray) else v) for k, v in build_request(observation(0), "go").items()}


def _raw_array_frame(key, dtype, data, shape):
    return msgpack.packb({**_plain_request(), key: {b"__ndarray__": True, b"data": data, b"dtype": dtype,
                                                     b"shape": shape}})


def _deep(depth):
    value = "go"
    for _ in range(depth):
        value = [value]
    return value


def _good_frame(seed=0):
    return packb(build_request(observation(seed), "move the square to the left"))


@pytest.mark.parametrize(("frame", "names"), [
    (b"\xc1\x00\x00", "must be a msgpack map"),
    (packb({k: v for k, v in build_request(observation(0), "go").items() if k != "observation/wrist_image"}),
     "missing key 'observation/wrist_image'"),
    (packb({**build_request(observation(0), "go"), "observation/image": np.zeros((32, 32), np.uint8)}),
     "'observation/image' must be uint8 (H, W, 3)"),
    (packb({**build_request(observation(0), "go"), "observation/image": np.zeros((32, 32, 3), np.float32)}),
     "'observation/image' must be uint8"),
    (msgpack.packb({**build_request(observation(0), "go"),
                    "observation/state": {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "|O", b"shape": [1]}},
                   default=lambda a: {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str,
                                      b"shape": a.shape}),
     "observation/state: dtype '|O' (object) is refused"),
    ("a text frame", "binary msgpack frames"),
    (_raw_array_frame("observation/state", "|S0", b"", [1]), "observation/state: dtype '|S0' has no size"),
    (_raw_array_frame("observation/state", "f4,,", b"\x00" * 16, [4]), "observation/state: 'f4,,' is not a numpy dtype"),
    (_raw_array_frame("observation/state", "<f4", b"\x00" * 4, [True]), "observation/state: array shape"),
    (msgpack.packb({**_plain_request(), "prompt": _deep(500)}), "more than 256 maps/lists"),
])
def test_a_bad_request_gets_an_error_naming_the_key_and_the_connection_goes_on(served, frame, names):
    ws = _raw(served.url)
    ws.send(frame)
    reply = ws.recv(timeout=10)
    assert isinstance(reply, str) and reply.startswith("bad request: ") and names in reply, reply
    ws.send(_good_frame())
    assert unpackb(ws.recv(timeout=10))["actions"].shape == (4, 4)
    ws.close()


def test_bad_requests_through_the_client_raise_request_rejected(served):
    with PolicyClient(served.url) as client:
        obs = observation(0)
        with pytest.raises(RequestRejected, match=r"'observation/state' must have shape \(4,\)"):
            client.infer({**obs, "state": np.zeros(3, np.float32)}, "go")
        assert client.infer(obs, "go")["actions"].shape == (4, 4)


def test_a_bug_on_the_server_answers_server_error_and_the_connection_goes_on():
    class Flaky(StubEngine):
        """Once armed, its state_dim fails once: a bug the request checks do not expect."""

        armed = False

        @property
        def state_dim(self):
            if self.armed:
                self.armed = False
                raise KeyError("a bug")
            return 10

        @state_dim.setter
        def state_dim(self, value):
            pass

    engine = Flaky()
    server = InProcessServer(engine)
    try:
        ws = _raw(server.url)
        engine.armed = True
        frame = packb(build_request(_stub_obs(), "go"))
        ws.send(frame)
        reply = ws.recv(timeout=10)
        assert isinstance(reply, str) and reply.startswith("server error: ") and "KeyError: 'a bug'" in reply
        assert "Traceback" not in reply and ".py" not in reply  # the traceback stays in the server's log
        assert not engine.armed  # (it was the bug that answered)
        ws.send(frame)
        assert unpackb(ws.recv(timeout=10))["actions"].shape == (4, 10)
        ws.close()
    finally:
        server.stop()
    assert server.error is None


def test_oversized_frame_closes_with_1009_and_the_client_says_so_without_resending():
    server = stub_server("--max_message_mb=0.25").wait_ready()
    try:
        ws = _raw(server.url)
        big = {**_stub_obs(), "agentview": np.zeros((512, 512, 3), np.uint8)}
        ws.send(packb(build_request(big, "go")))
        with pytest.raises(ConnectionClosedError) as info:
            ws.recv(timeout=10)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1009
        with PolicyClient(server.url) as client:
            with pytest.raises(RequestRejected, match=r"more than .* \(its max_message_bytes is 262144\).*"
                                                      r"--max_message_mb"):
                client.infer(big, "go")
            assert client.reconnects == 0
            # the server itself goes on, and so does the client
            assert client.infer(_stub_obs(), "go")["actions"].shape == (4, 10)
    finally:
        server.stop()


def test_healthz_answers_during_a_busy_inference_and_readyz_waits_for_the_model():
    # busy_ms: the stub computes in Python, holding the GIL (but for the interpreter's switches), as a model would
    server = stub_server("--busy_ms=3000", "--load_s=1.5", "--log_batches")
    clients = []
    try:
        assert server.get("/readyz")[0] == 503 and server.get("/healthz")[0] == 200  # loading
        server.wait_ready()
        clients.append(client := PolicyClient(server.url))
        worker = Worker(client.infer, _stub_obs(), "go")
        worker.start()
        server.wait_for_line(r"stub: batch")  # the 3 s inference is running
        times = []
        for _ in range(5):
            start = time.perf_counter()
            status, _ = server.get("/healthz")
            times.append(time.perf_counter() - start)
            assert status == 200
        assert worker.is_alive()  # all five answered while the inference ran
        assert min(times) < 0.1, times
        assert worker.result()["actions"].shape == (4, 10)
        # a reply later than request_timeout raises (and does not silently reconnect and resend)
        clients.append(impatient := PolicyClient(server.url, request_timeout=0.5))
        start = time.perf_counter()
        with pytest.raises(TimeoutError, match=r"no reply within 0\.5 s"):
            impatient.infer(_stub_obs(), "go")
        assert time.perf_counter() - start < 1.5 and impatient.reconnects == 0
        impatient.request_timeout = 30  # the next request runs on a new connection
        assert impatient.infer(_stub_obs(), "go")["actions"].shape == (4, 10)
    finally:
        for c in clients:
            c.close()
        server.stop()


def test_a_failed_load_closes_waiting_clients_with_1011_and_the_server_exits_with_the_error():
    server = stub_server("--load_s=2", "--fail_load=model.safetensors is missing")
    try:
        assert server.get("/readyz")[0] == 503
        waiting = Worker(PolicyClient, server.url)  # connects, then waits for the metadata
        waiting.start()
        with pytest.raises(ServerFailed, match=r"the policy failed to load: FileNotFoundError: model\.safetensors "
                                               r"is missing"):
            waiting.result(30)
        assert server.proc.wait(timeout=30) != 0
        assert "model.safetensors is missing" in server.log
    finally:
        server.stop()


def test_the_server_stops_at_once_when_told_to_while_loading():
    server = stub_server("--load_s=60")
    try:
        start = time.perf_counter()
        server.proc.terminate()
        assert server.proc.wait(timeout=20) == 0 and time.perf_counter() - start < 10
        assert "stopped while the policy was loading" in server.log
    finally:
        server.stop()


def test_a_request_whose_client_left_while_it_was_queued_is_never_run():
    class Gated(GatedEngine, StubEngine):
        pass

    engine = Gated()
    gate = engine.gate
    server = InProcessServer(engine, max_batch=1)
    try:
        first = PolicyClient(server.url)
        running = Worker(first.infer, _stub_obs(1), "go")
        running.start()
        deadline = time.monotonic() + 30
        while engine.batches != [[1.0]]:  # the first request runs and holds the worker
            assert time.monotonic() < deadline and running.is_alive()
            time.sleep(0.01)
        leaving = _raw(server.url)
        leaving.send(packb(build_request(_stub_obs(2), "go")))
        while server.server.batcher.queue.qsize() != 1:  # its request waits in the queue
            assert time.monotonic() < deadline
            time.sleep(0.01)
        leaving.close()
        while server.server.connections != 1:  # its handler saw the close, cancelled the job and ended
            assert time.monotonic() < deadline
            time.sleep(0.01)
        gate.set()
        assert running.result()["actions"][0, 0] == 1.0
        assert first.infer(_stub_obs(3), "go")["actions"][0, 0] == 3.0
        assert engine.batches == [[1.0], [3.0]]  # the request of the client that left never ran
        first.close()
    finally:
        gate.set()
        server.stop()
    assert server.error is None


def test_a_killed_and_restarted_server_is_serving_the_client_again_within_10_s():
    server = stub_server().wait_ready()
    restarted = None
    client = PolicyClient(server.url, retry_for=60)
    try:
        obs = {**_stub_obs(), "state": np.arange(10, dtype=np.float32)}
        client.infer(obs, "go")
        server.kill()
        # the next request finds the connection gone and reconnects with backoff while no server listens
        waiting = Worker(client.infer, obs, "go")
        waiting.start()
        time.sleep(1.0)
        assert waiting.is_alive() and client.reconnects == 0
        start = time.perf_counter()
        restarted = ServerProcess(["-m", "robomutual.serving.stubs", f"--port={server.port}"])
        reply = waiting.result(30)
        assert time.perf_counter() - start < 10
        assert client.reconnects == 1 and np.array_equal(reply["actions"][0], obs["state"])
    finally:
        client.close()
        server.stop()
        if restarted is not None:
            restarted.stop()


def test_the_episode_start_frame_is_the_clients_own_copy():
    server = InProcessServer(StubEngine())
    try:
        with PolicyClient(server.url) as client:
            obs = _stub_obs()
            obs["agentview"][:] = 7
            client.infer(obs, "go")
            obs["agentview"][:] = 9  # a robot loop that reuses its camera buffer
            # the frame a reconnect would send as the episode start is still the first one
            assert client._episode_frame is not obs["agentview"] and (client._episode_frame == 7).all()
    finally:
        server.stop()


def test_a_server_that_comes_back_with_another_policy_is_refused():
    server = stub_server("--state_dim=10").wait_ready()
    restarted = None
    client = PolicyClient(server.url, retry_for=30)
    try:
        client.infer(_stub_obs(), "go")
        server.kill()
        restarted = ServerProcess(["-m", "robomutual.serving.stubs", f"--port={server.port}", "--state_dim=6"])
        with pytest.raises(ServerChanged, match=r"came back serving another policy.*'dim': 10.*'dim': 6"):
            client.infer(_stub_obs(), "go")
    finally:
        client.close()
        server.stop()
        if restarted is not None:
            restarted.stop()


def test_a_token_is_required_when_set_and_checked_before_any_work():
    server = stub_server("--token=s3cret", "--log_batches").wait_ready()
    try:
        with pytest.raises(Unauthorized, match="refused the token"):
            PolicyClient(server.url)
        with pytest.raises(Unauthorized):
            PolicyClient(server.url, token="wrong")
        with pytest.raises(InvalidStatus) as info:  # refused at the handshake: no frame is ever read
            connect(server.url, additional_headers={"Authorization": "Api-Key wrong"}, legacy=True)
        assert info.value.response.status_code == 401
        assert server.get("/metadata")[0] == 401
        assert server.get("/metadata", {"Authorization": "Api-Key s3cret"})[0] == 200
        assert "stub: batch" not in server.log  # no model work for the refused clients
        with PolicyClient(server.url, token="s3cret") as client:
            assert client.metadata["server"]["token_required"] is True
            client.infer(_stub_obs(), "go")
        server.wait_for_line(r"stub: batch")  # (the log does show model work when there is some)
    finally:
        server.stop()
    with pytest.raises(InputError, match=r"--host=0\.0\.0\.0 exposes the policy"):
        ServeConfig(policy="x", host="0.0.0.0")
    assert ServeConfig(policy="x", host="0.0.0.0", token="t").host == "0.0.0.0"
    with pytest.raises(InputError, match="--sampler=dpm must be ddpm or ddim"):
        ServeConfig(policy="x", sampler="dpm")


def _hammer(url, n, barrier):
    """n requests after every client has connected; the batch sizes and the overloaded answers."""
    sizes, overloaded = [], []
    with PolicyClient(url) as client:
        barrier.wait()
        for _ in range(n):
            try:
                sizes.append(client.infer(_stub_obs(), "go")["server_timing"]["batch_size"])
            except ServerOverloaded as exc:
                overloaded.append(exc)
    return sizes, overloaded


def _clients(url, clients, n):
    barrier = threading.Barrier(clients, timeout=60)
    workers = [Worker(_hammer, url, n, barrier) for _ in range(clients)]
    for w in workers:
        w.start()
    results = [w.result(120) for w in workers]
    return [s for r, _ in results for s in r], [e for _, r in results for e in r]


def test_concurrent_clients_are_batched_and_a_full_queue_answers_overloaded():
    server = stub_server("--delay_ms=100", "--max_batch=8").wait_ready()
    try:
        sizes, errors = _clients(server.url, 4, 4)
        assert not errors and len(sizes) == 16 and max(sizes) > 1
    finally:
        server.stop()
    # four requests at once, one runs (1 s), one waits in the queue of one, the others are answered at once
    server = stub_server("--delay_ms=1000", "--max_batch=1", "--max_queue=1").wait_ready()
    try:
        sizes, errors = _clients(server.url, 4, 1)
        assert errors and sizes and len(sizes) + len(errors) == 4
        assert "queue of 1 requests is full" in str(errors[0])
    finally:
        server.stop()


def test_a_repeated_authorization_header_is_refused_and_logged_without_the_token():
    import socket

    server = stub_server("--token=s3cret").wait_ready()
    try:
        request = (f"GET /metadata HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nAuthorization: Api-Key s3cret\r\n"
                   "Authorization: Api-Key s3cret\r\nConnection: close\r\n\r\n").encode()
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
            sock.sendall(request)
            status_line = sock.recv(4096).split(b"\r\n", 1)[0]
        assert status_line.startswith(b"HTTP/1.1 401"), status_line  # ambiguous credentials: refused, not a 500
        assert server.get("/metadata", {"Authorization": "Api-Key wr0ng"})[0] == 401
        server.wait_for_line(r"refused /metadata from 127\.0\.0\.1")
        assert "s3cret" not in server.log and "wr0ng" not in server.log
        assert server.get("/healthz")[0] == 200  # the server is still up
    finally:
        server.stop()


def test_allowed_origins_parse_from_the_command_line():
    from draccus.argparsing import ArgumentParser

    cfg = ArgumentParser(ServeConfig).parse_args(["--policy=x", "--allowed_origins=https://a.example, http://b:3000"])
    assert cfg.origins == ("https://a.example", "http://b:3000")
    assert ArgumentParser(ServeConfig).parse_args(["--policy=x"]).origins == ()


def test_the_token_comes_from_a_file_or_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv("ROBOMUTUAL_TOKEN", raising=False)
    secret = tmp_path / "token"
    secret.write_text("  f1le-secret \nignored second line\n")
    assert ServeConfig(policy="x", host="0.0.0.0", token_file=str(secret)).token == "f1le-secret"
    monkeypatch.setenv("ROBOMUTUAL_TOKEN", "env-secret")
    assert ServeConfig(policy="x", host="0.0.0.0").token == "env-secret"
    assert ServeConfig(policy="x", token="flag").token == "flag"  # an explicit flag wins over the environment
    with pytest.raises(InputError, match="either --token or --token_file"):
        ServeConfig(policy="x", token="a", token_file=str(secret))
    with pytest.raises(InputError, match="is not a file"):
        ServeConfig(policy="x", token_file=str(tmp_path / "missing"))
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(InputError, match="empty token"):
        ServeConfig(policy="x", token_file=str(tmp_path / "empty"))
    monkeypatch.setenv("ROBOMUTUAL_TOKEN", " ")
    with pytest.raises(InputError, match=r"\$ROBOMUTUAL_TOKEN gives an empty token"):
        ServeConfig(policy="x")


def test_browser_origins_are_refused_unless_allowed():
    server = stub_server("--allowed_origins=https://ok.example,http://localhost:3000").wait_ready()
    try:
        with pytest.raises(InvalidStatus) as info:  # a web page in a local browser: refused at the handshake
            connect(server.url, origin="http://evil.example")
        assert info.value.response.status_code == 403
        assert server.get("/metadata", {"Origin": "http://evil.example"})[0] == 403
        server.wait_for_line(r"refused / from .*browser origin 'http://evil\.example'")
        with connect(server.url, origin="https://ok.example") as ws:  # a listed origin connects
            assert unpackb(ws.recv(timeout=10))["protocol_version"] == 1
        with PolicyClient(server.url) as client:  # robots and scripts send no Origin header
            client.infer(_stub_obs(), "go")
        assert server.get("/healthz", {"Origin": "http://evil.example"})[0] == 200  # probes reveal nothing
    finally:
        server.stop()


def test_an_idle_connection_does_not_make_a_lone_client_wait():
    server = stub_server("--max_wait_ms=500").wait_ready()
    try:
        idle = _raw(server.url)  # connected (a dashboard, a robot between episodes) but sends nothing
        with PolicyClient(server.url) as client:
            waits = [client.infer(_stub_obs(), "go")["server_timing"]["queue_ms"] for _ in range(3)]
        # counting the idle socket as a client that may send, each request waited the whole 500 ms for it
        assert max(waits) < 250, waits
        idle.close()
    finally:
        server.stop()


def test_connections_beyond_the_limit_are_refused_at_the_handshake():
    server = stub_server("--max_connections=1").wait_ready()
    try:
        first = _raw(server.url)
        with pytest.raises(InvalidStatus) as info:
            connect(server.url)
        assert info.value.response.status_code == 503
        assert "max_connections" in info.value.response.body.decode()
        assert server.get("/healthz")[0] == 200  # probes are still answered
        first.close()
        deadline = time.monotonic() + 10
        while True:  # the server counts the first connection out once its handler has ended
            try:
                with PolicyClient(server.url, retry_for=0) as client:
                    client.infer(_stub_obs(), "go")
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
    finally:
        server.stop()


def _readyz_turns_503(server, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if server.get("/readyz", timeout=1.0)[0] == 503:
                return True
        except OSError:  # the server is already gone
            return False
        time.sleep(0.02)
    return False


@contextlib.contextmanager
def _sigterm_during_a_request(delay_ms: int, drain_s: int):
    """A stub server whose one request runs ``delay_ms``; SIGTERM once it runs, and /readyz must turn 503 at once.
    Yields the server and the worker thread waiting for the request's reply."""
    import signal

    server = stub_server(f"--delay_ms={delay_ms}", f"--drain_s={drain_s}", "--log_batches").wait_ready()
    client = PolicyClient(server.url, retry_for=0)
    try:
        worker = Worker(client.infer, _stub_obs(), "go")
        worker.start()
        server.wait_for_line(r"stub: batch")  # the request is running
        server.proc.send_signal(signal.SIGTERM)
        assert _readyz_turns_503(server)  # load balancers stop sending at once
        yield server, worker
    finally:
        client.close()
        server.stop()


def test_sigterm_finishes_requests_in_flight_then_exits():
    with _sigterm_during_a_request(delay_ms=4000, drain_s=20) as (server, worker):
        reply = worker.result(timeout=20)  # the request in flight still gets its chunk
        assert reply["actions"].shape == (4, 10)
        assert server.proc.wait(timeout=20) == 0


def test_a_second_signal_stops_without_waiting_for_the_drain():
    import signal

    with _sigterm_during_a_request(delay_ms=20000, drain_s=60) as (server, worker):
        started = time.monotonic()
        server.proc.send_signal(signal.SIGTERM)
        server.proc.wait(timeout=15)  # not the 20 s request, not the 60 s drain
        assert time.monotonic() - started < 5
        with pytest.raises(Exception):  # noqa: B017 (the connection went away: which error depends on timing)
            worker.result(timeout=10)


def test_a_large_frame_decodes_off_the_event_loop():
    import urllib.request

    server = InProcessServer(StubEngine())
    real_parse = server.server._parse
    decoding = threading.Event()

    def slow_parse(frame):  # a decode that takes a while (a large frame on a slow machine)
        decoding.set()
        time.sleep(1.5)
        return real_parse(frame)

    server.server._parse = slow_parse
    try:
        ws = _raw(server.url)
        big = {"agentview": np.zeros((480, 640, 3), np.uint8), "wrist": np.zeros((480, 640, 3), np.uint8),
               "state": np.zeros(10, np.float32)}
        ws.send(packb(build_request(big, "go")))  # 1.8 MB: above the inline-decoding size
        assert decoding.wait(10)
        started = time.monotonic()
        with urllib.request.urlopen(server.url.replace("ws://", "http://") + "/healthz", timeout=10) as response:
            assert response.status == 200
        assert time.monotonic() - started < 1.0  # answered while the frame was still being decoded
        assert unpackb(ws.recv(timeout=10))["actions"].shape == (4, 10)
        ws.close()
    finally:
        server.stop()


def test_unknown_keys_are_ignored_and_logged_once_per_host_and_key_set():
    """What an openpi client of another robot sends: its own sensors beside our keys (issue 42). A client that
    reconnects is not logged again for the same keys within a minute; other keys are."""
    server = stub_server().wait_ready()
    extra = {"observation/joint_position": np.zeros(7, np.float64), "calibration": list(range(100)),
             "images": {"cam_high": np.zeros((4, 4, 3), np.uint8)}}
    try:
        for connection in range(2):
            ws = _raw(server.url)
            for step in range(3):
                obs = _stub_obs(10 * connection + step)
                ws.send(packb({**build_request(obs, "go"), **extra}))
                reply = ws.recv(timeout=10)
                assert not isinstance(reply, str), reply
                assert np.array_equal(unpackb(reply)["actions"][0], obs["state"])  # its own request's answer
            missing = {k: v for k, v in build_request(_stub_obs(), "go").items() if k != "observation/state"}
            ws.send(packb({**missing, **extra}))  # still refused, naming what was not read
            reply = ws.recv(timeout=10)
            assert reply.startswith("bad request: missing key 'observation/state'") and "'calibration'" in reply
            ws.close()
        with PolicyClient(server.url) as client:  # a request with only our keys logs nothing
            client.infer(_stub_obs(), "go")
        ws = _raw(server.url)  # the same host with another key set: logged
        ws.send(packb({**build_request(_stub_obs(), "go"), "gripper_width": 0.5}))
        assert not isinstance(ws.recv(timeout=10), str)
        ws.close()
    finally:
        server.stop()
    told = [line for line in server.final_log() if "the policy does not read" in line]
    assert len(told) == 2, told  # once for the first key set (two connections, six requests), once for the other
    assert "'calibration'" in told[0] and "'images'" in told[0] and "'observation/joint_position'" in told[0]
    assert "'gripper_width'" in told[1] and "'calibration'" not in told[1]
