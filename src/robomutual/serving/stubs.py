"""A stand-in policy for measuring and testing the server itself (``benchmarks/serving.py``, ``tests/serving``).

    python -m robomutual.serving.stubs --port=0                  # echo: actions repeat the state, no work
    python -m robomutual.serving.stubs --port=0 --delay_ms=20    # 20 ms per batch of any size (sleeps)
    python -m robomutual.serving.stubs --port=0 --busy_ms=2000   # 2 s per batch of pure Python (holds the GIL)

It goes through the same server, batcher, protocol checks and sessions as ``robomutual serve``; only the
model is replaced. No torch is imported, so a stub server starts in well under a second.
"""

from __future__ import annotations

import argparse
import asyncio
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from robomutual.serving.batcher import Job
from robomutual.serving.spec import Result, observation_spec


class StubEngine:
    """Actions: the state repeated ``chunk`` times (so a client can check it got its own reply).

    ``log_batches``: print ``stub: batch <first state value of each row>`` when a batch starts (tests read it to
    know that an inference is running and which requests ran). ``fail_load``: loading raises this message.
    """

    def __init__(self, delay_ms: float = 0.0, chunk: int = 4, state_dim: int = 10, load_s: float = 0.0,
                 busy_ms: float = 0.0, log_batches: bool = False, fail_load: str | None = None) -> None:
        self.delay, self.chunk, self.state_dim, self.load_s = delay_ms / 1000.0, chunk, state_dim, load_s
        self.busy, self.log_batches, self.fail_load = busy_ms / 1000.0, log_batches, fail_load
        self.batches: list[list[float]] = []  # per batch, the first state value of each row, in order
        self.wrist_view = True

    def load(self) -> None:
        time.sleep(self.load_s)
        if self.fail_load is not None:
            raise FileNotFoundError(self.fail_load)

    def metadata(self) -> dict[str, Any]:
        return {"policy": {"checkpoint": f"stub(delay_ms={1000 * self.delay:g}, busy_ms={1000 * self.busy:g})",
                           "checkpoint_id": "stub"},
                "observation": observation_spec(None, self.state_dim),
                "action": {"key": "actions", "dim": self.state_dim, "chunk": self.chunk, "dtype": "float32",
                           "control_hz": None},
                "prompt_kinds": {"text": ["prompt"]}}

    def new_session(self) -> dict[str, Any]:
        return {}

    def run_batch(self, jobs: Sequence[Job]) -> list[Result | Exception]:
        rows = [float(job.request.state[0]) if job.request.state.size else 0.0 for job in jobs]
        self.batches.append(rows)
        if self.log_batches:
            print(f"stub: batch {rows}", flush=True)
        if self.delay:
            time.sleep(self.delay)
        if self.busy:
            deadline = time.perf_counter() + self.busy
            while time.perf_counter() < deadline:  # pure Python: holds the GIL but for the interpreter's switches
                sum(range(1000))
        return [Result(np.tile(job.request.state.astype(np.float32), (self.chunk, 1))) for job in jobs]


def main(argv: Sequence[str] | None = None) -> None:
    from robomutual.serving.config import ServeConfig
    from robomutual.serving.server import PolicyServer

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--token", default=None)
    parser.add_argument("--delay_ms", type=float, default=0.0, help="sleep this long per batch")
    parser.add_argument("--busy_ms", type=float, default=0.0, help="compute in Python this long per batch")
    parser.add_argument("--load_s", type=float, default=0.0, help="pretend loading takes this long")
    parser.add_argument("--fail_load", default=None, help="loading fails with this message")
    parser.add_argument("--log_batches", action="store_true", help="print a line as each batch starts")
    parser.add_argument("--state_dim", type=int, default=10)
    parser.add_argument("--max_batch", type=int, default=16)
    parser.add_argument("--max_wait_ms", type=float, default=5.0)
    parser.add_argument("--max_queue", type=int, default=64)
    parser.add_argument("--max_message_mb", type=float, default=8.0)
    parser.add_argument("--max_connections", type=int, default=64)
    parser.add_argument("--drain_s", type=float, default=10.0)
    parser.add_argument("--allowed_origins", default="")
    args = parser.parse_args(argv)
    cfg = ServeConfig(host=args.host, port=args.port, token=args.token, max_batch=args.max_batch,
                      max_wait_ms=args.max_wait_ms, max_queue=args.max_queue, max_message_mb=args.max_message_mb,
                      allowed_origins=args.allowed_origins, max_connections=args.max_connections, drain_s=args.drain_s)
    engine = StubEngine(args.delay_ms, state_dim=args.state_dim, load_s=args.load_s, busy_ms=args.busy_ms,
                        log_batches=args.log_batches, fail_load=args.fail_load)
    asyncio.run(PolicyServer(engine, cfg).run())


if __name__ == "__main__":
    main()
