"""``robomutual serve``'s config (torch- and websockets-free: every verb's config loads without them); the server
(``serving.server``) and the entry point (``serving.cli``) read it."""

from __future__ import annotations

import ipaddress
import os
from dataclasses import dataclass, field
from pathlib import Path

from robomutual.errors import InputError
from robomutual.prompt_projection import ProjectionConfig
from robomutual.runs import RunConfig


@dataclass
class ServeConfig(RunConfig):
    # Short name for the run; part of the output folder's name.
    name: str = "serve"
    # Policy checkpoint folder (a `checkpoints/last` of `robomutual train`).
    policy: str | None = None
    # Encoder folder; default: the one the policy records.
    encoder_dir: str | None = None
    # 127.0.0.1 keeps the policy on this machine; any other address requires --token.
    host: str = "127.0.0.1"
    # 0 picks a free port (printed on the "listening on" line).
    port: int = 8000
    # Clients must send `Authorization: Api-Key <token>`; required when --host is not a loopback address. Prefer
    # --token_file or the ROBOMUTUAL_TOKEN environment variable: a --token on the command line shows in `ps`.
    token: str | None = None
    # A file whose first line is the token (read at start; the token is never logged or saved).
    token_file: str | None = None
    # Browser origins allowed to connect, comma-separated (e.g. https://dashboard.example,http://localhost:3000);
    # requests carrying any other Origin header are refused, so a web page open in a local browser cannot drive a
    # token-less loopback server. Robots and scripts send no Origin header and are not affected.
    allowed_origins: str = ""
    # Larger frames close the connection with code 1009 (message too big). A request holds 2-4 uint8 images: four
    # 640 x 480 camera frames are 3.5 MB; raise it for larger cameras (the server resizes to the policy's size).
    max_message_mb: float = 8.0
    # Connections beyond this many are refused at the handshake (HTTP 503).
    max_connections: int = 64
    # On SIGTERM / SIGINT: /readyz turns 503 and new connections are refused at once, requests in flight get this
    # long to finish, then connections close with 1001 (going away). A second signal skips the wait.
    drain_s: float = 10.0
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
    # Prompts of the modality the policy was not trained on: as they are, or projected into its training goals
    # (robomutual.policy.goal_bank; --projection.mode=bank).
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    # auto (CUDA when torch sees a GPU, else the CPU) | cpu | cuda | cuda:<index>: where the policy runs (noise is
    # drawn on the CPU, so a seed answers alike on any device). Untested on a GPU so far.
    device: str = "auto"
    # auto (bf16 autocast of the policy's view encoders on a GPU that computes bf16; off on CPUs) | true | false.
    bf16: str = "auto"

    @property
    def origins(self) -> tuple[str, ...]:
        """--allowed_origins as a tuple."""
        return tuple(o.strip() for o in self.allowed_origins.split(",") if o.strip())

    def __post_init__(self) -> None:
        for name in ("max_batch", "max_queue", "prompt_cache", "max_connections"):
            if getattr(self, name) < 1:
                raise InputError(f"--{name}={getattr(self, name)} must be >= 1")
        if self.bf16 not in ("auto", "true", "false"):  # runtime.BF16_SETTINGS (runtime loads torch)
            raise InputError(f"--bf16={self.bf16!r} must be auto, true or false")
        if self.drain_s < 0:
            raise InputError(f"--drain_s={self.drain_s} must be >= 0")
        if self.max_wait_ms < 0 or self.max_message_mb <= 0:
            raise InputError(f"--max_wait_ms={self.max_wait_ms} must be >= 0 and --max_message_mb="
                             f"{self.max_message_mb} > 0")
        if self.sampler not in (None, "ddpm", "ddim"):
            raise InputError(f"--sampler={self.sampler} must be ddpm or ddim (or left out: the policy's own)")
        if not 0 <= self.port < 65536:
            raise InputError(f"--port={self.port} must be in [0, 65535]")
        self.token = resolve_token(self.token, self.token_file)
        if not is_loopback(self.host) and not self.token:
            raise InputError(f"--host={self.host} exposes the policy beyond this machine: pass --token=<secret> "
                             "(clients send `Authorization: Api-Key <secret>`), or keep --host=127.0.0.1")


TOKEN_ENV = "ROBOMUTUAL_TOKEN"


def resolve_token(token: str | None, token_file: str | None) -> str | None:
    """The server's token: --token, else the first line of --token_file, else $ROBOMUTUAL_TOKEN, else None."""
    if token is not None and token_file is not None:
        raise InputError("pass either --token or --token_file, not both")
    source = "--token"
    if token_file is not None:
        path = Path(token_file).expanduser()
        if not path.is_file():
            raise InputError(f"--token_file={token_file} is not a file")
        try:
            lines = path.read_text().splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"--token_file={token_file} cannot be read as text ({type(exc).__name__})") from None
        token, source = (lines[0] if lines else ""), f"--token_file={token_file}"
    elif token is None and os.environ.get(TOKEN_ENV) is not None:
        token, source = os.environ[TOKEN_ENV], f"${TOKEN_ENV}"
    if token is not None and not token.strip():
        raise InputError(f"{source} gives an empty token; use a secret (for example `openssl rand -hex 16`) or none")
    return token.strip() if token is not None else None


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False
