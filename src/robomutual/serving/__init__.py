"""Serving a trained policy over openpi's wire protocol (msgpack-numpy over WebSocket).

- ``wire``: the msgpack-numpy format (no pickle, numeric arrays only)
- ``protocol``: request keys, their checks, episode starts (``reset``/``seed``), error prefixes
- ``spec``: the ``Engine`` interface, ``Result``, the observation spec (no torch)
- ``batcher``: the bounded queue and the inference worker thread that batches requests
- ``engine``: a checkpoint behind the batcher (sessions, prompt cache), ``sampler``: per-row-seeded batches
- ``server``: ``robomutual serve`` (WebSocket, /healthz, /readyz, /metadata, tokens, frame limit)
- ``client``: ``PolicyClient``; ``remote``: ``RemotePolicy`` (chunk execution: ``policy.execution``)
- ``stubs``: a stand-in policy for benchmarks and tests of the server itself

Importing this package loads nothing else: ``PolicyClient`` and friends (which need the ``serve`` extra:
websockets, msgpack) load on first use, so ``robomutual.serving.cli`` and with it every ``robomutual`` verb
works without the extra. Nothing here loads torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {"PolicyClient": "client", "RequestRejected": "client", "ServerChanged": "client", "ServerFailed": "client",
         "ServerOverloaded": "client", "ServingError": "client", "Unauthorized": "client", "GoalImage": "protocol"}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'robomutual.serving' has no attribute {name!r}")
    try:
        module = importlib.import_module(f"robomutual.serving.{_LAZY[name]}")
    except ImportError as exc:
        raise ImportError(f"robomutual.serving.{name} needs the serve extra ({exc}): "
                          "pip install 'robomutual[serve]'") from exc
    value = getattr(module, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])
