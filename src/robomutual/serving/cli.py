"""``robomutual serve``'s entry point (the server itself, and websockets, load only when it runs); its config is
``serving.config.ServeConfig``."""

from __future__ import annotations

import asyncio
import json
from dataclasses import replace

from robomutual.errors import InputError
from robomutual.runs import make_run_dir
from robomutual.serving.config import ServeConfig

__all__ = ["ServeConfig", "serve"]


def serve(cfg: ServeConfig) -> None:
    """The `serve` verb: load ``--policy`` and answer requests until SIGINT / SIGTERM."""
    try:
        from robomutual.serving.server import PolicyServer
    except ImportError as exc:
        raise InputError(f"`robomutual serve` needs the serve extra ({exc}): pip install 'robomutual[serve]'") from exc
    from robomutual.runtime import resolve_device  # torch: only where a policy is served (stubs load none)
    from robomutual.serving.engine import PolicyEngine

    if not cfg.policy:
        raise InputError("--policy is required: a checkpoint folder of `robomutual train`")
    engine = PolicyEngine(cfg.policy, cfg.encoder_dir, cfg.sampler, cfg.seed, cfg.threads, cfg.prompt_cache,
                          device=str(resolve_device(cfg.device)), projection=cfg.projection,
                          bf16=cfg.bf16)
    # the saved config must not leak the secret
    run_dir = make_run_dir("serve", replace(cfg, token="<redacted>", token_file=None) if cfg.token else cfg)
    server = PolicyServer(engine, cfg)
    asyncio.run(server.run(on_ready=lambda: (run_dir / "metadata.json").write_text(
        json.dumps(server.metadata(), indent=2) + "\n")))
