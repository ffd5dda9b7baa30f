"""``robomutual serve``'s config and entry point (the server itself, and websockets, load only when it runs)."""

from __future__ import annotations

import asyncio
import ipaddress
import json
from dataclasses import dataclass, replace

from robomutual.errors import InputError
from robomutual.runs import RunConfig, make_run_dir


@dataclass
class ServeConfig(RunConfig):
    name: str = "serve"
    # Policy checkpoint folder (a `checkpoints/last` of `robomutual train`).
    policy: str | None = None
    # Encoder folder; default: the one the policy records.
    encoder_dir: str | None = None
    # 127.0.0.1 keeps the policy on this machine; any other address requires --token.
    host: str = "127.0.0.1"
    # 0 picks a free port (printed on the "listening on" line).
    port: int = 8000
    # Clients must send `Authorization: Api-Key <token>`; required when --host is not a loopback address.
    token: str | None = None
    # Larger frames close the connection with code 1009 (message too big).
    max_message_mb: float = 64.0
    # Requests that arrive together run as one batch of at most this many rows.
    max_batch: int = 16
    # How long a batch waits for more requests while other connections may still send.
    max_wait_ms: float = 5.0
    # Requests waiting beyond this many are answered "overloaded" at once.
    max_queue: int = 64
    # ddpm | ddim; default: the policy's own.
    sampler: str | None = None
    # Distinct prompts whose goal vectors are kept.
    prompt_cache: int = 1024

    def __post_init__(self) -> None:
        for name in ("max_batch", "max_queue", "prompt_cache"):
            if getattr(self, name) < 1:
                raise InputError(f"--{name}={getattr(self, name)} must be >= 1")
        if self.max_wait_ms < 0 or self.max_message_mb <= 0:
            raise InputError(f"--max_wait_ms={self.max_wait_ms} must be >= 0 and --max_message_mb="
                             f"{self.max_message_mb} > 0")
        if self.sampler not in (None, "ddpm", "ddim"):
            raise InputError(f"--sampler={self.sampler} must be ddpm or ddim (or left out: the policy's own)")
        if not 0 <= self.port < 65536:
            raise InputError(f"--port={self.port} must be in [0, 65535]")
        if self.token is not None and not self.token.strip():
            raise InputError("--token is empty; pass a secret (for example `openssl rand -hex 16`) or leave it out")
        if not is_loopback(self.host) and not self.token:
            raise InputError(f"--host={self.host} exposes the policy beyond this machine: pass --token=<secret> "
                             "(clients send `Authorization: Api-Key <secret>`), or keep --host=127.0.0.1")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def serve(cfg: ServeConfig) -> None:
    """The `serve` verb: load ``--policy`` and answer requests until SIGINT / SIGTERM."""
    try:
        from robomutual.serving.server import PolicyServer
    except ImportError as exc:
        raise InputError(f"`robomutual serve` needs the serve extra ({exc}): pip install 'robomutual[serve]'") from exc
    from robomutual.serving.engine import PolicyEngine

    if not cfg.policy:
        raise InputError("--policy is required: a checkpoint folder of `robomutual train`")
    engine = PolicyEngine(cfg.policy, cfg.encoder_dir, cfg.sampler, cfg.seed, cfg.threads, cfg.prompt_cache)
    # the saved config must not leak the secret
    run_dir = make_run_dir("serve", replace(cfg, token="<redacted>") if cfg.token else cfg)
    server = PolicyServer(engine, cfg)
    asyncio.run(server.run(on_ready=lambda: (run_dir / "metadata.json").write_text(
        json.dumps(server.metadata(), indent=2) + "\n")))
