"""Training checkpoints as directories, written atomically, with a ``last`` link (LeRobot's layout).

    <run>/checkpoints/<step:06d>/   the model files + training_state/state.pt (optimizer, scheduler, RNG, step)
    <run>/checkpoints/last -> <step:06d>
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import torch


def save_checkpoint(run_dir: Path, step: int, write: Callable[[Path], None]) -> Path:
    """Call ``write(folder)`` on a temporary folder, then rename it into place and repoint ``last``."""
    root = Path(run_dir) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final, tmp = root / f"{step:06d}", root / f".{step:06d}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    write(tmp)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    link_tmp = root / ".last.tmp"
    link_tmp.unlink(missing_ok=True)
    link_tmp.symlink_to(final.name)
    os.replace(link_tmp, root / "last")
    return final


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint folder from itself, a checkpoints/ folder, or a run folder (following ``last``)."""
    path = Path(path)
    for candidate in (path, path / "last", path / "checkpoints" / "last"):
        if (candidate / TRAINING_STATE).is_file():
            return candidate.resolve()
    raise FileNotFoundError(f"no checkpoint ({TRAINING_STATE}) at {path}, {path / 'last'} or {path / 'checkpoints/last'}")


TRAINING_STATE = "training_state/state.pt"


def save_training_state(folder: Path, state: dict) -> None:
    (Path(folder) / "training_state").mkdir(parents=True, exist_ok=True)
    torch.save(state, Path(folder) / TRAINING_STATE)


def rng_state() -> dict[str, torch.Tensor]:
    return {"torch": torch.get_rng_state()}


def load_training_state(folder: Path) -> dict:
    # weights_only: a checkpoint is data, never code
    return torch.load(Path(folder) / TRAINING_STATE, map_location="cpu", weights_only=True)
