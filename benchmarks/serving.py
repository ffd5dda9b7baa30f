"""What serving costs on top of inference, and how the server shares itself between clients (loopback).

    python benchmarks/serving.py                       # quiet machine; about two minutes
    python benchmarks/serving.py --policy=<checkpoint> # part 2 with a trained checkpoint instead of a random one

1. Protocol overhead: an echo policy (no work), two 224x224x3 uint8 images and a 10-d state, ``--calls`` round
   trips after ``--warmup``: p50 / p99 in ms. Target p50 < 1 ms, p99 < 3 ms. In alternating blocks with the same
   frames sent to a bare websockets server that answers at once (no decoding, no worker thread): the floor that
   the loopback, websockets and this machine's thread wake-ups set, and our time over it.
2. A real policy at batch 1 (the ``cpu`` profile, DDIM-10, one torch thread on both sides): client round trip
   minus in-process ``Policy.select_action``, p50 / p99. Target < 2 ms / 5 ms. Without ``--policy`` the
   checkpoint has random weights (the cost does not depend on them).
3. Concurrency: a stub that costs 20 ms per batch of any size; 1, 4 and 16 closed-loop clients for
   ``--duration`` s each (64x64 images, so that the clients' own encoding does not saturate a small machine):
   throughput, p99, per-client request counts. Targets at 16 clients: throughput >= 4x one client's,
   p99 <= 3x one client's, max/min requests per client <= 1.5.
4. Against openpi's pattern: the same stub and frames served the way openpi's ``WebsocketPolicyServer`` does
   (inference on the event loop, one policy call per request, no batching), beside ours in alternating rounds,
   1 and 16 clients: ratios ours / openpi-style. Targets: p50 at one client <= 1.3x; at 16 clients >= 4x the
   throughput with p99 <= 0.5x.

Servers run as their own processes; clients here. Prints JSON (ms, requests/s, ratios, targets met).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

from robomutual.serving import PolicyClient
from robomutual.serving.wire import packb


class Server:
    """A server process; stopped (killed if need be) when it fails to start, so a failed run leaves none behind."""

    def __init__(self, args: list[str], ready_timeout: float = 120.0) -> None:
        env = {**os.environ, "ROBOMUTUAL_THREADS": os.environ.get("ROBOMUTUAL_THREADS", "1")}
        self.proc = subprocess.Popen([sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, env=env)
        try:
            self._wait_ready(ready_timeout)
        except BaseException:
            self.stop()
            raise

    def _wait_ready(self, timeout: float) -> None:
        lines = []
        for line in self.proc.stdout:
            lines.append(line)
            match = re.search(r"listening on (ws://\S+)", line)
            if match:
                self.url = match.group(1)
                break
        else:
            raise RuntimeError("server did not start:\n" + "".join(lines))
        threading.Thread(target=lambda: [None for _ in self.proc.stdout], daemon=True).start()  # drain
        http = self.url.replace("ws://", "http://", 1)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode} before it was ready")
            try:
                with urllib.request.urlopen(http + "/readyz", timeout=2) as r:
                    if r.status == 200:
                        return
            except OSError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server not ready after {timeout:.0f} s")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def observation(size: int, state_dim: int = 10, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"agentview": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "state": rng.standard_normal(state_dim).astype(np.float32)}


def percentiles(seconds: list[float]) -> dict[str, float]:
    ms = 1000 * np.asarray(seconds)
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99))}


def timed(fn, calls: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(calls):
        start = time.perf_counter()
        fn()
        out.append(time.perf_counter() - start)
    return out


def serve_forever(handler) -> None:
    """Serve the WebSocket ``handler`` on a free loopback port with a /readyz that answers 200 (what ``Server``
    waits for), announcing the address as ``robomutual serve`` does."""
    import asyncio
    from http import HTTPStatus

    from websockets.asyncio.server import serve

    def ready(connection, request):
        return connection.respond(HTTPStatus.OK, "ready\n") if request.path == "/readyz" else None

    async def main() -> None:
        async with serve(handler, "127.0.0.1", 0, compression=None, max_size=2**26, process_request=ready) as srv:
            print(f"listening on ws://127.0.0.1:{srv.sockets[0].getsockname()[1]}", flush=True)
            await asyncio.Future()

    asyncio.run(main())


def bare_echo_server() -> None:
    """websockets alone: answer every frame with one fixed reply, no decoding, no worker thread (the floor)."""
    reply = packb({"actions": np.zeros((4, 10), np.float32),
                   "server_timing": {"infer_ms": 0.0, "queue_ms": 0.0, "batch_size": 1}, "prompt_cached": True})

    async def handler(ws) -> None:
        await ws.send(reply)  # the "metadata"
        async for _ in ws:
            await ws.send(reply)

    serve_forever(handler)


def openpi_style_server(delay_ms: float) -> None:
    """openpi's serving pattern over the same stub engine and frames: inference on the event loop, one policy call
    per request, no batching, no worker thread (openpi's ``WebsocketPolicyServer`` calls ``policy.infer`` inside its
    connection handler). Parses and answers with robomutual's own wire and protocol code, so only the scheduling
    differs from ``robomutual serve``."""
    from robomutual.serving.batcher import Job
    from robomutual.serving.protocol import KEYS, parse_request
    from robomutual.serving.stubs import StubEngine
    from robomutual.serving.wire import unpack_request

    engine = StubEngine(delay_ms)

    async def handler(ws) -> None:
        await ws.send(packb(engine.metadata()))
        session = engine.new_session()
        async for frame in ws:
            msg, skipped = unpack_request(frame, KEYS)
            job = Job(session, parse_request(msg, engine.state_dim, engine.wrist_view, ignored=skipped))
            started = time.perf_counter()
            result = engine.run_batch([job])[0]  # blocks the event loop, as openpi's server does
            infer_ms = 1000 * (time.perf_counter() - started)
            await ws.send(packb({"actions": result.actions, "prompt_cached": result.prompt_cached,
                                 "server_timing": {"infer_ms": infer_ms, "queue_ms": 0.0, "batch_size": 1}}))

    serve_forever(handler)


def protocol_overhead(calls: int, warmup: int, blocks: int = 5) -> dict:
    """Our server (echo stub) and the bare websockets floor, in alternating blocks so both see the same machine."""
    from websockets.sync.client import connect

    from robomutual.serving.protocol import build_request

    ours = Server(["-m", "robomutual.serving.stubs", "--port=0", "--state_dim=10"])
    try:
        bare = Server([__file__, "--bare_echo_server"])
    except BaseException:
        ours.stop()
        raise
    try:
        obs = observation(224)
        frame = packb(build_request(obs, "open the drawer"))  # the same bytes our client sends
        with PolicyClient(ours.url) as client, connect(bare.url, compression=None, max_size=2**26) as ws:
            ws.recv()

            def bare_call() -> None:
                ws.send(frame)
                ws.recv()

            times: dict[str, list[float]] = {"robomutual": [], "websockets_floor": []}
            for _ in range(blocks):
                per_block = calls // blocks
                times["robomutual"] += timed(lambda: client.infer(obs, "open the drawer"), per_block, warmup)
                times["websockets_floor"] += timed(bare_call, per_block, warmup)
    finally:
        ours.stop()
        bare.stop()
    result = percentiles(times["robomutual"])
    floor = percentiles(times["websockets_floor"])
    result.update(websockets_floor=floor, over_floor_p50_ms=result["p50_ms"] - floor["p50_ms"],
                  target_met=result["p50_ms"] < 1 and result["p99_ms"] < 3)
    return result


def random_checkpoint(folder: Path) -> Path:
    """A `cpu`-profile, DDIM-10 checkpoint with random weights and the default (MiniLM + ResNet18) encoder."""
    import torch

    from robomutual.encoders import EncoderConfig, MultimodalEncoder
    from robomutual.gap import GapConfig, GapReducer, GapStats
    from robomutual.policy.checkpoint import save_policy
    from robomutual.policy.configuration import PolicyConfig
    from robomutual.policy.modeling import RoboMutualPolicy
    from robomutual.policy.normalization import MinMax

    torch.manual_seed(0)
    encoder = MultimodalEncoder(EncoderConfig(image_size=64)).eval()
    encoder.save(folder / "encoder")
    stats = GapStats.fit(torch.randn(64, encoder.dim), torch.randn(16, encoder.dim), encoder=encoder.identity)
    cfg = PolicyConfig(profile="cpu", sampler="ddim", ddim_steps=10, state_dim=10, action_dim=7)
    model = RoboMutualPolicy(cfg, GapReducer(GapConfig(), stats), MinMax(-torch.ones(7), torch.ones(7)),
                             MinMax(-torch.ones(10), torch.ones(10)))
    return save_policy(folder / "policy", model, model.state_dict(), encoder.identity, str(folder / "encoder"))


def policy_overhead(checkpoint: Path | None, calls: int, warmup: int, image: int) -> dict:
    import torch

    from robomutual.policy.inference import Policy, TextPrompt

    torch.set_num_threads(1)  # as the server runs (ROBOMUTUAL_THREADS=1)
    trained = checkpoint is not None
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = checkpoint or random_checkpoint(Path(tmp))
        local = Policy.from_pretrained(checkpoint, sampler="ddim")
        state_dim = local.model.cfg.state_dim
        obs, prompt = observation(image, state_dim), TextPrompt("open the drawer")
        server = Server(["-m", "robomutual.cli", "serve", f"--policy={checkpoint}", "--port=0", "--threads=1",
                         "--sampler=ddim", f"--output_dir={tmp}/serve"])
        try:
            with PolicyClient(server.url) as client:
                remote: list[float] = []
                in_process: list[float] = []
                # interleaved, so both see the same machine load
                for i in range(warmup + calls):
                    t0 = time.perf_counter()
                    client.infer(obs, prompt)
                    t1 = time.perf_counter()
                    local.select_action(obs, prompt)
                    t2 = time.perf_counter()
                    if i >= warmup:
                        remote.append(t1 - t0)
                        in_process.append(t2 - t1)
        finally:
            server.stop()
    r, p = percentiles(remote), percentiles(in_process)
    over = {"p50_ms": r["p50_ms"] - p["p50_ms"], "p99_ms": r["p99_ms"] - p["p99_ms"]}
    return {"round_trip": r, "select_action": p, "overhead": over,
            "target_met": over["p50_ms"] < 2 and over["p99_ms"] < 5, "trained_checkpoint": trained}


def closed_loop(url: str, clients: int, duration: float, image: int) -> dict:
    latencies: list[list[float]] = [[] for _ in range(clients)]
    start_gate, stop = threading.Barrier(clients + 1, timeout=120), threading.Event()
    errors: list[BaseException] = []

    def run(i: int) -> None:
        try:
            obs = observation(image, seed=i)
            with PolicyClient(url) as client:
                client.infer(obs, "go")  # warm
                start_gate.wait()
                while not stop.is_set():
                    t0 = time.perf_counter()
                    client.infer(obs, "go")
                    latencies[i].append(time.perf_counter() - t0)
        except BaseException as exc:  # a client that fails must not leave the others waiting at the gate
            errors.append(exc)
            start_gate.abort()
            stop.set()

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    try:
        start_gate.wait()
        time.sleep(duration)
    except threading.BrokenBarrierError:
        pass  # a client failed: its error is raised below
    finally:
        stop.set()
        for t in threads:
            t.join()
    real = [e for e in errors if not isinstance(e, threading.BrokenBarrierError)]
    if real or errors:
        raise RuntimeError(f"{len(real or errors)} of {clients} clients failed") from (real or errors)[0]
    counts = [len(x) for x in latencies]
    result = {"clients": clients, "requests_per_s": sum(counts) / duration,
              **percentiles([s for x in latencies for s in x]),
              "max_over_min_requests": max(counts) / max(1, min(counts))}
    return result


def concurrency(duration: float, image: int) -> dict:
    server = Server(["-m", "robomutual.serving.stubs", "--port=0", "--delay_ms=20", "--max_batch=16"])
    try:
        rows = {n: closed_loop(server.url, n, duration, image) for n in (1, 4, 16)}
    finally:
        server.stop()
    one, many = rows[1], rows[16]
    ratios = {"throughput_16_over_1": many["requests_per_s"] / one["requests_per_s"],
              "p99_16_over_1": many["p99_ms"] / one["p99_ms"],
              "max_over_min_requests_16": many["max_over_min_requests"]}
    met = (ratios["throughput_16_over_1"] >= 4 and ratios["p99_16_over_1"] <= 3
           and ratios["max_over_min_requests_16"] <= 1.5)
    return {"rows": list(rows.values()), **ratios, "target_met": met}


def against_openpi_style(duration: float, image: int, delay_ms: float = 20.0, rounds: int = 2) -> dict:
    """``robomutual serve``'s scheduling against openpi's (``openpi_style_server``) on the same 20 ms stub engine and
    frames, at 1 and 16 closed-loop clients, the two servers measured in alternating rounds (the same machine
    load): ratios ours / openpi-style. Targets: p50 at one client <= 1.3 x; at 16 clients >= 4 x the throughput with
    p99 <= 0.5 x."""
    ours = Server(["-m", "robomutual.serving.stubs", "--port=0", f"--delay_ms={delay_ms:g}", "--max_batch=16"])
    try:
        openpi = Server([__file__, f"--openpi_style_server={delay_ms:g}"])
    except BaseException:
        ours.stop()
        raise
    runs: dict[tuple[str, int], list[dict]] = {}
    try:
        for _ in range(rounds):
            for name, server in (("robomutual", ours), ("openpi_style", openpi)):
                for clients in (1, 16):
                    runs.setdefault((name, clients), []).append(closed_loop(server.url, clients, duration, image))
    finally:
        ours.stop()
        openpi.stop()

    def merged(name: str, clients: int) -> dict:  # the median of the rounds, per measure
        rows = runs[(name, clients)]
        return {key: float(np.median([r[key] for r in rows])) for key in ("requests_per_s", "p50_ms", "p99_ms")}

    table = {f"{name}_{clients}": merged(name, clients) for name in ("robomutual", "openpi_style") for clients in (1, 16)}
    ratios = {"p50_1_client": table["robomutual_1"]["p50_ms"] / table["openpi_style_1"]["p50_ms"],
              "throughput_16_clients": table["robomutual_16"]["requests_per_s"]
              / table["openpi_style_16"]["requests_per_s"],
              "p99_16_clients": table["robomutual_16"]["p99_ms"] / table["openpi_style_16"]["p99_ms"]}
    met = ratios["p50_1_client"] <= 1.3 and ratios["throughput_16_clients"] >= 4 and ratios["p99_16_clients"] <= 0.5
    return {"ratios_ours_over_openpi_style": ratios, "target_met": met, "measured": table,
            "engine": f"stub, {delay_ms:g} ms per batch", "rounds": rounds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=500)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--duration", type=float, default=5.0, help="seconds per concurrency setting")
    parser.add_argument("--policy", type=Path, default=None, help="a trained checkpoint for part 2")
    parser.add_argument("--policy_image", type=int, default=224, help="camera size sent to the real policy")
    parser.add_argument("--concurrency_image", type=int, default=64)
    parser.add_argument("--skip", nargs="*", default=[], choices=["protocol", "policy", "concurrency", "openpi"])
    parser.add_argument("--bare_echo_server", action="store_true", help=argparse.SUPPRESS)  # part 1's floor
    parser.add_argument("--openpi_style_server", type=float, default=None, help=argparse.SUPPRESS)  # part 4's
    args = parser.parse_args()
    if args.bare_echo_server:
        return bare_echo_server()
    if args.openpi_style_server is not None:
        return openpi_style_server(args.openpi_style_server)
    out = {}
    if "protocol" not in args.skip:
        out["protocol_echo"] = protocol_overhead(args.calls, args.warmup)
    if "policy" not in args.skip:
        out["policy_batch1"] = policy_overhead(args.policy, args.calls, args.warmup, args.policy_image)
    if "concurrency" not in args.skip:
        out["concurrency_20ms_stub"] = concurrency(args.duration, args.concurrency_image)
    if "openpi" not in args.skip:
        out["against_openpi_style"] = against_openpi_style(args.duration, args.concurrency_image)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
