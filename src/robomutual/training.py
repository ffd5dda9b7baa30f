"""Pieces every training loop here shares: the learning-rate schedule and the optional loggers."""

from __future__ import annotations

import math
from pathlib import Path

from robomutual.errors import InputError


def warmup_cosine(step: int, total: int, warmup: int, min_ratio: float, start_ratio: float = 0.1) -> float:
    """LR multiplier: linear warm-up from ``start_ratio`` over ``warmup`` steps, then cosine to ``min_ratio``."""
    if step < warmup:
        return start_ratio + (1 - start_ratio) * step / max(1, warmup)
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


class Loggers:
    """Optional TensorBoard and wandb (``WANDB_MODE=offline`` works) on the main process only."""

    def __init__(self, run_dir: Path, name: str, config: dict, tensorboard: bool, wandb: bool, is_main: bool) -> None:
        self.tb = self.run = None
        if not is_main:
            return
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as exc:
                raise InputError("--tensorboard=true needs the tensorboard package: pip install -e '.[logging]'") from exc
            self.tb = SummaryWriter(str(run_dir / "tensorboard"))
        if wandb:
            try:
                import wandb as wandb_module
            except ImportError as exc:
                raise InputError("--wandb=true needs wandb: pip install -e '.[logging]'") from exc
            self.run = wandb_module.init(project="robomutual", name=name, dir=str(run_dir), config=config)

    def log(self, values: dict[str, float], step: int) -> None:
        if self.tb is not None:
            for key, value in values.items():
                self.tb.add_scalar(key, value, step)
        if self.run is not None:
            self.run.log(values, step=step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        if self.run is not None:
            self.run.finish()
