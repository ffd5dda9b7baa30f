"""Pieces every training loop here shares: the learning-rate schedule and the optional loggers."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import torch

from robomutual.errors import InputError


def warmup_cosine(step: int, total: int, warmup: int, min_ratio: float, start_ratio: float = 0.1) -> float:
    """LR multiplier: linear warm-up from ``start_ratio`` over ``warmup`` steps, then cosine to ``min_ratio``."""
    if step < warmup:
        return start_ratio + (1 - start_ratio) * step / max(1, warmup)
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def ema_decay(step: int, max_decay: float, power: float = 0.0) -> float:
    """EMA decay after ``step`` optimizer steps: ``max_decay`` itself when ``power`` is 0, else diffusion_policy's
    warm-up 1 - (1 + step)^-power capped at ``max_decay``, so early averages forget the random init quickly
    (power 0.75 averages over ~the last 180 steps at step 1,000 and ~600 at step 5,000)."""
    if power <= 0:
        return max_decay
    return min(max_decay, max(0.0, 1.0 - (1.0 + step) ** -power))


@torch.no_grad()
def update_ema(ema: torch.nn.Module, model: torch.nn.Module, decay: float) -> None:
    """ema <- decay * ema + (1 - decay) * model for the parameters; buffers (BatchNorm running statistics) are
    copied, not averaged: the EMA model uses the live ones."""
    for e, p in zip(ema.parameters(), model.parameters(), strict=True):
        e.lerp_(p, 1 - decay)
    for e, b in zip(ema.buffers(), model.buffers(), strict=True):
        e.copy_(b)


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


class TrainingProgress:
    """Progress bar, periodic loss / lr / samples-per-second records, loggers, and history.jsonl at the end."""

    def __init__(self, desc: str, total: int, initial: int, log_every: int, loggers: Loggers, show: bool) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=initial, desc=desc, disable=not show)
        self.total, self.log_every, self.loggers = total, log_every, loggers
        self.history: list[dict[str, float]] = []
        self.tick, self.seen = time.perf_counter(), 0

    def due(self, step: int) -> bool:
        """Whether ``update(step, ...)`` will write a record (every ``log_every`` steps and the last)."""
        return step % self.log_every == 0 or step == self.total

    def update(self, step: int, samples: int, loss: torch.Tensor, lr: float,
               extra: dict[str, float] | None = None) -> None:
        """Count a step; on logging steps record loss, lr, throughput and ``extra`` (scalars by name)."""
        self.seen += samples
        self.bar.update(1)
        if not self.due(step):
            return
        rate = self.seen / (time.perf_counter() - self.tick)
        record = {"step": step, "loss": loss.item(), "lr": lr, "samples_per_s": rate, **(extra or {})}
        self.history.append(record)
        self.bar.set_postfix(loss=f"{record['loss']:.4f}", sps=f"{rate:.0f}")
        self.loggers.log({k: v for k, v in record.items() if k != "step"}, step)
        self.tick, self.seen = time.perf_counter(), 0

    def close(self, run_dir: Path | None) -> None:
        """Close the bar and loggers; append the records to ``run_dir/history.jsonl`` (main process only)."""
        self.bar.close()
        self.loggers.close()
        if run_dir is not None:
            with (Path(run_dir) / "history.jsonl").open("a") as f:
                for record in self.history:
                    f.write(json.dumps(record) + "\n")
