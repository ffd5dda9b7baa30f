"""Run directories and the config every CLI verb shares.

Every verb writes under ``outputs/<verb>/<date>/<time>_<name>/`` (or ``--output_dir``) and saves its
resolved config there as ``config.json``, so any output can be traced back to the exact flags.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass
from pathlib import Path

import draccus

from robomutual.errors import InputError
from robomutual.presets import rebuild_presets


@dataclass
class RunConfig:
    """Flags shared by every verb."""

    # Short name for the run; part of the output folder's name.
    name: str = "run"
    # Root under which outputs/<verb>/<date>/<time>_<name>/ is created.
    output_root: Path = Path("outputs")
    # Write exactly here instead (created if missing; a config.json already there is replaced).
    output_dir: Path | None = None
    # torch intra-op threads; default: the ROBOMUTUAL_THREADS variable, else every available core.
    threads: int | None = None
    # Seed of every random draw of the run; the same seed and flags reproduce it.
    seed: int = 0

    def __post_init__(self) -> None:
        # first, so that a verb's own checks see its nested configs with their flags on top of its defaults
        rebuild_presets(self)


def make_run_dir(verb: str, cfg: RunConfig, now: dt.datetime | None = None) -> Path:
    """Create the run folder for ``verb`` and save ``cfg`` in it as config.json."""
    if cfg.output_dir is not None:
        run_dir = Path(cfg.output_dir)
    else:
        now = now or dt.datetime.now()
        safe_name = "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in cfg.name) or "run"
        run_dir = Path(cfg.output_root) / verb.replace(" ", "_") / now.strftime("%Y-%m-%d") / f"{now:%H-%M-%S}_{safe_name}"
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder {run_dir} ({exc}); pass a writable --output_dir") from exc
    config = {"verb": verb, "config": draccus.encode(cfg)}
    (run_dir / "config.json").write_text(json.dumps(config, indent=2, default=str) + "\n")
    return run_dir
