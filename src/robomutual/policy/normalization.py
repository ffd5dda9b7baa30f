"""Min-max normalisation of actions and states to [-1, 1], fitted on every sample of the dataset.

(The official code fits the action range on the first action of each chunk only; here every action counts.)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from robomutual.errors import InputError


@dataclass
class MinMax:
    low: torch.Tensor
    high: torch.Tensor

    @classmethod
    def fit(cls, x: torch.Tensor, name: str) -> MinMax:
        if x.ndim != 2 or x.shape[0] == 0 or not bool(torch.isfinite(x).all()):
            raise InputError(f"{name} statistics need a finite, non-empty (N, D) tensor, got {tuple(x.shape)}")
        return cls(x.min(0).values.float(), x.max(0).values.float())

    def _span(self) -> torch.Tensor:
        # a constant dimension (e.g. an unused gripper) maps to 0 instead of dividing by zero
        return torch.where(self.high - self.low > 1e-8, self.high - self.low, torch.ones_like(self.low))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return 2 * (x - self.low.to(x)) / self._span().to(x) - 1

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        return (y + 1) / 2 * self._span().to(y) + self.low.to(y)

    def state_dict(self, prefix: str) -> dict[str, torch.Tensor]:
        return {f"{prefix}.low": self.low.contiguous(), f"{prefix}.high": self.high.contiguous()}

    @classmethod
    def from_state(cls, state: dict[str, torch.Tensor], prefix: str, source: str) -> MinMax:
        try:
            return cls(state[f"{prefix}.low"], state[f"{prefix}.high"])
        except KeyError as exc:
            raise InputError(f"{source} lacks the {prefix} normalisation statistics ({exc})") from exc
