"""Process-level settings: torch threads and seeding, and the machine a run's times were measured on.

Why threads are set deliberately: on a small CPU machine two torch threads give the best step rate
only when nothing else runs; any other CPU load (a simulator, a data-generation worker) slows a
two-thread step by 4-17x. Processes that share the CPU with simulation should use one thread.
"""

from __future__ import annotations

import os
import platform
import random
import subprocess
import time

import numpy as np
import torch

THREADS_ENV = "ROBOMUTUAL_THREADS"


DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str) -> torch.device:
    """``--device``: auto (CUDA when torch sees a GPU, else the CPU) | cpu | cuda (refused where there is none)."""
    if name not in DEVICES and not str(name).startswith("cuda:"):
        from robomutual.errors import InputError

        raise InputError(f"device={name!r} must be one of {DEVICES} (or cuda:<index>)")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if str(name).startswith("cuda") and not torch.cuda.is_available():
        from robomutual.errors import InputError

        raise InputError(f"device={name!r} but torch sees no CUDA device here (torch.cuda.is_available() is False, "
                         f"torch {torch.__version__}): pass --device=cpu, or auto")
    return torch.device(name)


def native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX512-BF16 or AMX). Without it, bf16 autocast is emulated
    and slower than fp32: a `cpu`-profile policy step ran at 0.4x and a resnet18 pretraining step at 0.5x of
    fp32 on an AVX512 Xeon without BF16 (docs/results.md), where it is 2x faster on a CPU that has it. The
    CPU defaults (policy `cpu` profiles, grids' and the quickstart's pretraining) use bf16 only where native."""
    cpu = getattr(torch, "cpu", None)
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(cpu, name, lambda: False)()) for name in checks)


BF16_SETTINGS = ("auto", "true", "false")


def inference_bf16(setting: str, device: torch.device | str, default: bool = False) -> bool:
    """``--bf16`` when acting: auto (on a CUDA GPU that computes bfloat16 natively, compute capability 8 or more;
    on a CPU the checkpoint's own ``default``: a batch of one runs 2.6x slower in bf16 there) | true | false."""
    if setting not in BF16_SETTINGS:
        from robomutual.errors import InputError

        raise InputError(f"bf16={setting!r} must be one of {BF16_SETTINGS}")
    device = torch.device(device)
    if setting == "auto":
        # is_bf16_supported() also says yes where bf16 is emulated (T4, V100): ask for the capability instead
        return torch.cuda.get_device_capability(device)[0] >= 8 if device.type == "cuda" else default
    warn_if_emulated_bf16(setting == "true", device)
    return setting == "true"


def warn_if_emulated_bf16(bf16: bool, device: torch.device | str = "cpu") -> None:
    """Say so when bf16 was asked for on a CPU that only emulates it (a run this slow is rarely intended)."""
    if bf16 and torch.device(device).type == "cpu" and not native_bf16():
        print("note: bf16 autocast on this CPU (no AVX512-BF16 / AMX) is emulated and slower than fp32 "
              "(0.4-0.5x of fp32 on an AVX512 Xeon without BF16); pass bf16=false to train in fp32", flush=True)


def available_cores() -> int:
    """Cores this process may run on (respects taskset / cgroup affinity, unlike os.cpu_count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else what ``platform`` knows)."""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine_description() -> dict:
    """What a wall time depends on: the CPU, the cores this process may use, native bf16, torch, the GPUs.

    Grids resume across machines (an archive carries their cells), so each session's time is recorded with the
    machine that spent it: the same cell took 9 min on one 2-core CPU and 33 min on another."""
    return {"cpu": cpu_model(), "cores": available_cores(), "native_bf16": native_bf16(),
            "torch": torch.__version__, "gpus": gpu_names()}


def matmul_gflops(seconds: float = 1.0, size: int = 1024) -> float:
    """The fp32 matrix-multiply rate of this process's threads right now (GFLOP/s): the machine's speed that day,
    printed beside a wall time (the same 2-core CPU ran 0.5-1x of its quiet speed under other load)."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b  # warm-up (thread pool, allocation)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        a @ b
        count += 1
    return 2 * size**3 * count / (time.perf_counter() - start) / 1e9


def gpu_names() -> list[str]:
    """The CUDA GPUs' names, read with ``nvidia-smi`` rather than ``torch.cuda.get_device_name``: that would create
    a CUDA context in a grid's driver process, holding memory on a GPU its workers train on (or failing on a GPU
    in exclusive-process mode)."""
    count = torch.cuda.device_count()  # NVML's count where it can: no context
    if count == 0:
        return []
    try:
        listed = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                                text=True, timeout=20, check=True).stdout.split("\n")
        names = [name.strip() for name in listed if name.strip()]
    except (OSError, subprocess.SubprocessError):
        names = []
    # a description, not a result: where the names cannot be read, say how many GPUs there were
    return names or [f"{count} CUDA device(s), names not readable"]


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
