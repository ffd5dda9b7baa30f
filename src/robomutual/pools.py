"""Ending ``multiprocessing`` worker pools cleanly; imports no torch, as the environment and demo workers that use
it load none."""

from __future__ import annotations

import time
from multiprocessing.pool import Pool


def finish_pool(pool: Pool, grace_s: float = 60.0) -> None:
    """Close a pool whose work is done and wait up to ``grace_s`` for its workers to exit on their own (leaving the
    pool's ``with`` afterwards terminates any that is left). Terminated workers never run their finalizers, so the
    semaphores they made stay behind and the resource tracker warns of "leaked semaphore objects" when the program
    ends; workers that exit normally release them."""
    pool.close()
    deadline = time.monotonic() + grace_s
    # read the workers again until none is alive: with maxtasksperchild the pool's handler thread may still add a
    # replacement just after close() (multiprocessing keeps them in Pool._pool)
    while time.monotonic() < deadline:
        alive = [p for p in list(getattr(pool, "_pool", [])) if p.is_alive()]
        if not alive:
            return
        alive[0].join(timeout=min(0.5, max(0.0, deadline - time.monotonic())))
