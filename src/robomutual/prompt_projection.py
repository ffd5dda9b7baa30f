"""How prompts of the modality a policy was not trained on reach it: the setting shared by eval, serve and the
quickstart (torch-free, so that configs load without it; the projection itself is ``robomutual.policy.goal_bank``)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from robomutual.errors import InputError

PROJECTIONS = ("none", "bank", "paired")


@dataclass
class ProjectionConfig:
    """How a prompt of the modality a policy was not trained on reaches it (robomutual.policy.goal_bank)."""

    # none (the collapsed prompt as it is: the paper's method) | bank (DeCap's projection onto the policy's
    # training goals, weighted by cross-modal cosines) | paired (weighted by same-modality cosines with the
    # training demos' other-modality embeddings)
    mode: str = "none"
    # Softmax temperature of the weights (smaller: nearer the single most similar training goal), or auto: the
    # rule of robomutual.policy.goal_bank.choose_temperature, which reads the checkpoint's training demos only
    # (leave-one-demo-out: the temperature that maximises their other-modality embeddings' projected margin over
    # the nearest other task), recorded in the checkpoint's goal bank when it is trained.
    temperature: float | str = "auto"

    def __post_init__(self) -> None:
        if self.mode not in PROJECTIONS:
            raise InputError(f"projection mode={self.mode!r} is not one of {PROJECTIONS}")
        if self.temperature == "auto":
            return
        try:
            self.temperature = float(self.temperature)
        except (TypeError, ValueError):
            raise InputError(f"projection temperature={self.temperature!r} must be a number > 0 or 'auto'") from None
        if not (self.temperature > 0.0 and math.isfinite(self.temperature)):
            raise InputError(f"projection temperature={self.temperature!r} must be > 0 (or 'auto')")
