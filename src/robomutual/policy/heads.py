"""Action heads: how the policy's network turns (observation features, goal) into a chunk of normalised actions.

Every head shares the observation encoders, FiLM and the goal path; it decides only what the network is trained
to output and how a chunk is read from it (``PolicyConfig.head``):

- ``ddpm``: diffusion over the chunk with diffusers' DDPM / DDIM schedulers (the paper's, IDQL's VP schedule).
  ``prediction`` is what the network predicts: ``epsilon`` (the paper's), ``sample`` (the clean chunk x0) or
  ``v_prediction``. A multimodal sampler: two ways round an obstacle stay two ways.
- ``flow``: flow matching (rectified flow, pi0's recipe): x_s = (1 - s) x0 + s noise, the network predicts the
  velocity (noise - x0), sampled from pure noise with ``flow_steps`` Euler steps of diffusers'
  FlowMatchEulerDiscreteScheduler. Multimodal too.
- ``regression``: the chunk itself, in one deterministic forward pass (MSE or L1, as ACT). It averages the modes of
  multimodal demos (``benchmarks/action_heads_bimodal.py``): for scripted experts, not for human teleoperation.

A head is a strategy, not a module: it holds no weights, so a checkpoint's parameters are the network's whatever
the head (and checkpoints saved before heads existed load as ``ddpm`` / ``epsilon``, bit for bit).
``predict(t, x)`` is the network with its conditioning bound: ``t`` the (N,) time input, ``x`` the (N, chunk, A)
noisy chunk (both None for the regression head).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from diffusers import FlowMatchEulerDiscreteScheduler

from robomutual.errors import InputError
from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.diffusion import add_noise, make_scheduler

Predict = Callable[[torch.Tensor | None, torch.Tensor | None], torch.Tensor]
Generators = torch.Generator | Sequence[torch.Generator] | None


def initial_noise(batch: int, shape: tuple[int, ...], generator: Generators, device: torch.device) -> torch.Tensor:
    """(batch, *shape) standard normal noise: from one generator, or one per row in the order and shape a batch of
    one draws it (a row's sample then does not depend on the rows beside it)."""
    if isinstance(generator, Sequence):
        return torch.cat([torch.randn(1, *shape, generator=g, device=g.device).to(device) for g in generator])
    where = generator.device if generator is not None else device
    return torch.randn(batch, *shape, generator=generator, device=where).to(device)


class DiffusionHead:
    """DDPM training with the chosen prediction target; DDPM (ancestral) or DDIM sampling."""

    name = "ddpm"
    noisy_input = True  # the network reads (t, noisy chunk)

    def __init__(self, cfg: PolicyConfig) -> None:
        self.cfg = cfg
        self.train_scheduler = make_scheduler("ddpm", cfg.diffusion_steps, cfg.beta_min, cfg.beta_max, cfg.prediction)

    def loss(self, predict: Predict, x0: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """(N,) MSE of the network's prediction against its target (the noise, x0, or v)."""
        noisy, noise, t = add_noise(self.train_scheduler, x0, generator)
        if self.cfg.prediction == "epsilon":
            target = noise
        elif self.cfg.prediction == "sample":
            target = x0
        else:
            target = self.train_scheduler.get_velocity(x0, noise, t)
        return (predict(t, noisy) - target).pow(2).flatten(1).mean(1)

    def sample(self, predict: Predict, batch: int, shape: tuple[int, int], generator: Generators,
               device: torch.device, sampler: str | None = None) -> torch.Tensor:
        sampler = sampler or self.cfg.sampler
        scheduler = make_scheduler(sampler, self.cfg.diffusion_steps, self.cfg.beta_min, self.cfg.beta_max,
                                   self.cfg.prediction)
        scheduler.set_timesteps(self.cfg.ddim_steps if sampler == "ddim" else self.cfg.diffusion_steps)
        rows = list(generator) if isinstance(generator, Sequence) else None
        x = initial_noise(batch, shape, generator, device)
        for t in scheduler.timesteps:
            out = predict(torch.full((batch,), int(t), device=device), x)  # fp32: bf16 makes the MLP slower on CPU
            # DDPM draws its step noise from the generator (diffusers moves CPU draws to the sample's device), one
            # per row where each row has its own; DDIM with eta=0 draws none
            if rows is not None and sampler == "ddpm":
                x = torch.cat([scheduler.step(out[i:i + 1], int(t), x[i:i + 1], generator=g).prev_sample
                               for i, g in enumerate(rows)])
            else:
                x = scheduler.step(out, int(t), x, generator=None if rows is not None else generator).prev_sample
        return x


class FlowHead:
    """Flow matching: x_s = (1 - s) x0 + s noise, velocity target (noise - x0), Euler steps from s = 1 to 0.

    The network's time input is s * diffusion_steps, so the Fourier time features see the range the DDPM head's
    integer steps span (0 .. T).
    """

    name = "flow"
    noisy_input = True

    def __init__(self, cfg: PolicyConfig) -> None:
        self.cfg = cfg

    def time_input(self, s: torch.Tensor) -> torch.Tensor:
        return s * self.cfg.diffusion_steps

    def draw_levels(self, n: int, generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
        """(n,) noise levels s in (0, 1): uniform, or Beta(1.5, 1) (pi0's: more weight on the noisier levels)."""
        where = generator.device if generator is not None else device
        u = torch.rand(n, generator=generator, device=where)
        if self.cfg.flow_time == "beta":
            # inverse CDF of Beta(1.5, 1): F(s) = s^1.5
            u = u.pow(1.0 / 1.5)
        return u.clamp(1e-4, 1.0).to(device)

    def loss(self, predict: Predict, x0: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        s = self.draw_levels(x0.shape[0], generator, x0.device)
        where = generator.device if generator is not None else x0.device
        noise = torch.randn(x0.shape, generator=generator, device=where, dtype=x0.dtype).to(x0.device)
        level = s.view(-1, *([1] * (x0.ndim - 1)))
        noisy = (1 - level) * x0 + level * noise
        return (predict(self.time_input(s), noisy) - (noise - x0)).pow(2).flatten(1).mean(1)

    def sample(self, predict: Predict, batch: int, shape: tuple[int, int], generator: Generators,
               device: torch.device, sampler: str | None = None) -> torch.Tensor:
        # num_train_timesteps only scales diffusers' timestep labels (sigma * N); shift 1: the plain linear schedule
        scheduler = FlowMatchEulerDiscreteScheduler(num_train_timesteps=1000, shift=1.0)
        # sigmas 1 -> 1/flow_steps evenly, then 0: flow_steps Euler steps of equal size from pure noise to the chunk
        steps = self.cfg.flow_steps
        scheduler.set_timesteps(sigmas=[1.0 - i / steps for i in range(steps)], device=device)
        x = initial_noise(batch, shape, generator, device)
        for i, t in enumerate(scheduler.timesteps):
            s = scheduler.sigmas[i].to(device=device, dtype=torch.float32)
            x = scheduler.step(predict(self.time_input(s.expand(batch)), x), t, x).prev_sample
        return x


class RegressionHead:
    """The chunk in one deterministic pass, MSE or L1 on the normalised chunk."""

    name = "regression"
    noisy_input = False

    def __init__(self, cfg: PolicyConfig) -> None:
        self.cfg = cfg

    def loss(self, predict: Predict, x0: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        error = predict(None, None) - x0
        return (error.abs() if self.cfg.regression_loss == "l1" else error.pow(2)).flatten(1).mean(1)

    def sample(self, predict: Predict, batch: int, shape: tuple[int, int], generator: Generators,
               device: torch.device, sampler: str | None = None) -> torch.Tensor:
        return predict(None, None)


ActionHead = DiffusionHead | FlowHead | RegressionHead
HEAD_CLASSES: dict[str, type] = {"ddpm": DiffusionHead, "flow": FlowHead, "regression": RegressionHead}


def make_head(cfg: PolicyConfig) -> ActionHead:
    return HEAD_CLASSES[cfg.head](cfg)


def check_sampler(cfg: PolicyConfig, sampler: str | None) -> None:
    """A sampler override (eval's / serve's --sampler) only means something to the ddpm head."""
    if sampler is not None and cfg.head != "ddpm":
        raise InputError(f"--sampler={sampler} chooses the ddpm head's sampler, but this policy's head is "
                         f"{cfg.head!r} ({'flow_steps Euler steps' if cfg.head == 'flow' else 'one deterministic pass'}):"
                         f" leave --sampler out")
