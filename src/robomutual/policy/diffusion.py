"""Diffusion over action chunks with diffusers' schedulers and the discrete VP beta schedule of IDQL.

beta_t = 1 - exp(-b_min / T - (b_max - b_min) (2t - 1) / (2 T^2)),  t = 1..T   (T = 25, b_min 0.1, b_max 10)
Training: DDPM with epsilon (the paper's), x0 or v prediction (policy.heads). Sampling: DDPM ancestral over all T steps, or DDIM over fewer; samples
clipped to [-1, 1] (actions are min-max normalised to that range).
"""

from __future__ import annotations

import numpy as np
import torch
from diffusers import DDIMScheduler, DDPMScheduler


def vp_betas(steps: int, beta_min: float, beta_max: float) -> np.ndarray:
    t = np.arange(1, steps + 1, dtype=np.float64)
    alpha = np.exp(-beta_min / steps - 0.5 * (beta_max - beta_min) * (2 * t - 1) / steps**2)
    return 1.0 - alpha


def make_scheduler(kind: str, steps: int, beta_min: float, beta_max: float, prediction: str = "epsilon"):
    """A diffusers DDPM / DDIM scheduler on the VP schedule; ``prediction`` is its prediction_type (epsilon |
    sample | v_prediction)."""
    betas = vp_betas(steps, beta_min, beta_max)
    common = {"num_train_timesteps": steps, "trained_betas": betas.tolist(), "clip_sample": True,
              "clip_sample_range": 1.0, "prediction_type": prediction}
    if kind == "ddpm":
        return DDPMScheduler(**common, variance_type="fixed_small")
    # "trailing" starts at the noisiest step T-1 (24, 21, ..., 1 for T=25, 10 steps). "leading" (diffusers'
    # default) would start at T - T/n (20, 18, ..., 0 here): the sampler would never denoise from the
    # near-pure-noise levels that training covers and that a sample starts from.
    return DDIMScheduler(**common, set_alpha_to_one=True, timestep_spacing="trailing")


def add_noise(scheduler: DDPMScheduler, x0: torch.Tensor, generator: torch.Generator | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(noisy x_t, the noise, t) with t uniform over the training steps, per sample."""
    # draw where the generator lives (a CPU generator keeps runs reproducible on any device), then move
    where = generator.device if generator is not None else x0.device
    t = torch.randint(0, scheduler.config.num_train_timesteps, (x0.shape[0],), generator=generator, device=where)
    noise = torch.randn(x0.shape, generator=generator, device=where, dtype=x0.dtype)
    t, noise = t.to(x0.device), noise.to(x0.device)
    return scheduler.add_noise(x0, noise, t), noise, t
