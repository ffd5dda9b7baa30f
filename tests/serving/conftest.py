"""Serving fixtures: a tiny goal-sensitive checkpoint and real server processes on loopback."""

from __future__ import annotations

import asyncio
import contextlib
import os
import queue
import re
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import tiny_policy_config

REPO = Path(__file__).resolve().parents[2]
LISTENING = re.compile(r"listening on (ws://[^\s]+)")

# a token exported in the developer's shell would make every token-less server of these tests refuse its clients
# (ServeConfig reads $ROBOMUTUAL_TOKEN); removed before any server, session-scoped ones included, starts
os.environ.pop("ROBOMUTUAL_TOKEN", None)


def server_env() -> dict[str, str]:
    # one torch thread per server: the test machine is small and shared
    return {**os.environ, "ROBOMUTUAL_THREADS": "1", "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1",
            "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


class ServerProcess:
    """A server started as its own process; ``url`` is read off its "listening on" line."""

    def __init__(self, args: list[str], start_timeout: float = 120.0) -> None:
        self.args = args
        self.proc = subprocess.Popen([sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, env=server_env(), cwd=REPO)
        self.lines: list[str] = []
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._pumping = threading.Thread(target=self._pump, daemon=True)
        self._pumping.start()
        deadline = time.monotonic() + start_timeout
        while True:
            try:
                line = self._lines.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                line = ""
            if line is None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"server {args} did not start:\n{self.log}")
            match = LISTENING.search(line or "")
            if match:
                self.url = match.group(1)
                self.http = self.url.replace("ws://", "http://", 1)
                self.port = int(self.url.rsplit(":", 1)[1])
                return

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)
            self._lines.put(line)
        self._lines.put(None)

    @property
    def log(self) -> str:
        return "".join(self.lines)

    def final_log(self, timeout: float = 10.0) -> list[str]:
        """Every line the process printed, once it has exited (``lines`` may still lag behind its pipe)."""
        self.proc.wait(timeout=timeout)
        self._pumping.join(timeout)
        return self.lines

    def wait_for_line(self, pattern: str, after: int = 0, timeout: float = 30.0) -> int:
        """The index of the first output line from ``after`` on that matches ``pattern`` (a regex)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for i in range(after, len(self.lines)):
                if re.search(pattern, self.lines[i]):
                    return i
            if self.proc.poll() is not None and not any(re.search(pattern, x) for x in self.lines[after:]):
                raise RuntimeError(f"server exited with {self.proc.returncode} before printing {pattern!r}:\n{self.log}")
            time.sleep(0.01)
        raise RuntimeError(f"server did not print {pattern!r} within {timeout} s:\n{self.log}")

    def get(self, path: str, headers: dict[str, str] | None = None, timeout: float = 5.0) -> tuple[int, str]:
        request = urllib.request.Request(self.http + path, headers=headers or {})
        try:
            with urllib.request.urlopen(request, timeout=timeout) as response:
                return response.status, response.read().decode()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read().decode()

    def wait_ready(self, timeout: float = 120.0) -> ServerProcess:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log}")
            if self.get("/readyz")[0] == 200:
                return self
            time.sleep(0.1)
        raise RuntimeError(f"server not ready after {timeout} s:\n{self.log}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()


class Worker(threading.Thread):
    """A thread whose exception is raised again by ``result()`` (a failure on a thread must fail the test)."""

    def __init__(self, target, *args) -> None:
        super().__init__(daemon=True)
        self._target_fn, self._args = target, args
        self.error: BaseException | None = None
        self.value = None

    def run(self) -> None:
        try:
            self.value = self._target_fn(*self._args)
        except BaseException as exc:
            self.error = exc

    def result(self, timeout: float = 60.0):
        self.join(timeout)
        if self.is_alive():
            raise TimeoutError(f"{self._target_fn.__name__} still running after {timeout} s")
        if self.error is not None:
            raise self.error
        return self.value


class GatedEngine:
    """Mixed into a stub engine: its first batch runs, then waits until ``gate`` is set (a request held in
    inference while the test queues others behind it)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.gate = threading.Event()

    def run_batch(self, jobs):
        rows = super().run_batch(jobs)
        if len(self.batches) == 1:
            assert self.gate.wait(30), "the test never opened the gate"
        return rows


class InProcessServer:
    """A ``PolicyServer`` on a thread of the test process (real sockets), for tests that look at its engine
    or at what ``run()`` raised."""

    def __init__(self, engine, ready: bool = True, server_cls=None, **flags) -> None:
        from robomutual.serving.cli import ServeConfig
        from robomutual.serving.server import PolicyServer

        self.engine = engine
        self.server = (server_cls or PolicyServer)(engine, ServeConfig(port=0, **flags))
        self.error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self.thread = threading.Thread(target=self._main, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 30
        while self.server.port is None:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"in-process server did not start: {self.error!r}")
            time.sleep(0.01)
        self.url = f"ws://127.0.0.1:{self.server.port}"
        while ready and not self.server.ready.is_set():
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"in-process server did not get ready: {self.error!r}")
            time.sleep(0.01)

    def _main(self) -> None:
        async def main() -> None:
            self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
            await self.server.run(stop=self._stop, announce=False)

        try:
            asyncio.run(main())
        except BaseException as exc:
            self.error = exc

    def stop(self, timeout: float = 30.0) -> None:
        if self.thread.is_alive() and self._loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop already ended
                self._loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "the in-process server did not stop"


def stub_server(*flags: str) -> ServerProcess:
    return ServerProcess(["-m", "robomutual.serving.stubs", "--port=0", *flags])


def policy_server(checkpoint: Path, out: Path, *flags: str) -> ServerProcess:
    return ServerProcess(["-m", "robomutual.cli", "serve", f"--policy={checkpoint}", "--port=0", "--threads=1",
                          f"--output_dir={out}", *flags])


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_data, tmp_path_factory) -> Path:
    """A 4-step policy on the square corpus; the goal also feeds the denoiser, so actions depend on the prompt
    from the first step (FiLM alone starts goal-blind)."""
    from robomutual.policy.train import TrainConfig, train

    out = tmp_path_factory.mktemp("serving_policy")
    run = train(TrainConfig(dataset=str(tiny_data["episodes"]), embeddings=str(tiny_data["embeddings"]),
                            encoder_dir=str(tiny_data["encoder"]), policy=tiny_policy_config(goal_to_denoiser=True),
                            steps=4, batch_size=8, warmup_steps=1, output_dir=out / "train", progress=False,
                            threads=1))
    return run / "checkpoints" / "last"


def observation(seed: int, size: int = 32, state_dim: int = 4) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"agentview": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "state": rng.standard_normal(state_dim).astype(np.float32)}
