"""Process-level settings: torch threads and seeding.

Why threads are set deliberately: on a small CPU machine two torch threads give the best step rate
only when nothing else runs; any other CPU load (a simulator, a data-generation worker) slows a
two-thread step by 4-17x. Processes that share the CPU with simulation should use one thread.
"""

from __future__ import annotations

import os
import random

import numpy as np
import torch

THREADS_ENV = "ROBOMUTUAL_THREADS"


def available_cores() -> int:
    """Cores this process may run on (respects taskset / cgroup affinity, unlike os.cpu_count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def configure_threads(threads: int | None = None) -> int:
    """Set torch's intra-op threads and return the number used.

    ``threads`` wins; else the ``ROBOMUTUAL_THREADS`` environment variable; else every available core.
    Inter-op threads are set to 1: our graphs are sequential and extra inter-op threads only compete.
    """
    if threads is None and os.environ.get(THREADS_ENV):
        raw = os.environ[THREADS_ENV]
        try:
            threads = int(raw)
        except ValueError:
            raise ValueError(f"{THREADS_ENV}={raw!r} is not an integer; set it to a thread count such as 1 or 2") from None
    if threads is None:
        threads = available_cores()
    if threads < 1:
        raise ValueError(f"threads={threads} must be >= 1")
    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        # Inter-op threads can only be set before the first parallel op; keep what is there.
        pass
    return threads


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch generators for a reproducible run."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (seeds the legacy global generator third-party code uses)
    torch.manual_seed(seed)
