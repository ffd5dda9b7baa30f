"""``RoboMutualPolicy``: observation + goal embedding -> action chunk, by diffusion.

goal embedding (cache or encoder) -> GapReducer (collapse; corrupt when training; normalise) -> FiLM in both
view encoders -> features ++ state -> residual-MLP denoiser -> DDPM / DDIM over a chunk of normalised actions.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from robomutual.encoders.visual import IMAGENET_MEAN, IMAGENET_STD
from robomutual.errors import InputError
from robomutual.gap.reducer import GapReducer
from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.diffusion import add_noise, make_scheduler
from robomutual.policy.networks import FiLMResNet, ResidualMLPDenoiser
from robomutual.policy.normalization import MinMax


class RoboMutualPolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig, reducer: GapReducer, action_norm: MinMax, state_norm: MinMax) -> None:
        super().__init__()
        self.cfg = cfg
        self.reducer = reducer
        self.action_norm, self.state_norm = action_norm, state_norm
        if action_norm.low.numel() != cfg.action_dim or state_norm.low.numel() != cfg.state_dim:
            raise InputError(f"normalisation has {action_norm.low.numel()} action / {state_norm.low.numel()} state dims, "
                             f"the config says {cfg.action_dim} / {cfg.state_dim}")
        cond = reducer.output_dim
        self.agent_encoder = FiLMResNet(cfg.backbone, cond, cfg.film_hidden_mult)
        self.wrist_encoder = FiLMResNet(cfg.backbone, cond, cfg.film_hidden_mult)
        self.denoiser = ResidualMLPDenoiser(cfg, 2 * self.agent_encoder.out_dim)
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.train_scheduler = make_scheduler("ddpm", cfg.diffusion_steps, cfg.beta_min, cfg.beta_max)

    # --- inputs --------------------------------------------------------------------------------------
    def prepare_images(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3) -> normalised float (B, 3, S, S) at the policy's image size."""
        if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise InputError(f"images must be uint8 (B, H, W, 3), got {images.dtype} {tuple(images.shape)}")
        x = images.permute(0, 3, 1, 2).float().div_(255.0)
        size = self.cfg.image_size
        if x.shape[-2:] != (size, size):
            x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
        x = (x - self.pixel_mean) / self.pixel_std
        return x.contiguous(memory_format=torch.channels_last) if self.cfg.channels_last else x

    def goal_vectors(self, embeddings: torch.Tensor, modality: torch.Tensor | str,
                     generator: torch.Generator | None = None) -> torch.Tensor:
        """Reduced unit goal vectors; ``modality`` is 'visual', 'text', or a bool tensor (True = text) per row."""
        if isinstance(modality, str):
            return self.reducer(embeddings, modality, generator=generator)
        out = torch.empty(embeddings.shape[0], self.reducer.output_dim, dtype=embeddings.dtype, device=embeddings.device)
        for flag, name in ((False, "visual"), (True, "text")):
            rows = modality == flag
            if bool(rows.any()):
                out[rows] = self.reducer(embeddings[rows], name, generator=generator)
        return out

    def features(self, agent: torch.Tensor, wrist: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        # bf16 autocast speeds training up 2x on AMX CPUs, but at batch 1 (acting) it is 2.6x slower than fp32
        bf16 = self.cfg.bf16 and (self.training or self.cfg.bf16_inference)
        with torch.autocast(agent.device.type, dtype=torch.bfloat16, enabled=bf16):
            feats = torch.cat([self.agent_encoder(agent, goal), self.wrist_encoder(wrist, goal)], dim=-1)
        return feats.float()

    # --- training ------------------------------------------------------------------------------------
    def compute_loss(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """Epsilon-prediction MSE on one batch: agent/wrist uint8 images, state, action chunk, goal embedding."""
        goal = self.goal_vectors(batch["goal"], batch["goal_is_text"], generator)
        feats = self.features(self.prepare_images(batch["agent"]), self.prepare_images(batch["wrist"]), goal)
        x0 = self.action_norm.normalize(batch["actions"])
        noisy, noise, t = add_noise(self.train_scheduler, x0, generator)
        eps = self.denoiser(feats, t, noisy, self.state_norm.normalize(batch["state"]))
        return F.mse_loss(eps, noise)

    def forward(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        return self.compute_loss(batch, generator)

    # --- inference -----------------------------------------------------------------------------------
    @torch.no_grad()
    def sample_chunk(self, agent: torch.Tensor, wrist: torch.Tensor, state: torch.Tensor, goal: torch.Tensor,
                     sampler: str | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, chunk, action_dim) actions in the env's units; ``goal`` is already reduced (goal_vectors)."""
        sampler = sampler or self.cfg.sampler
        scheduler = make_scheduler(sampler, self.cfg.diffusion_steps, self.cfg.beta_min, self.cfg.beta_max)
        scheduler.set_timesteps(self.cfg.ddim_steps if sampler == "ddim" else self.cfg.diffusion_steps)
        feats = self.features(self.prepare_images(agent), self.prepare_images(wrist), goal)
        state = self.state_norm.normalize(state)
        where = generator.device if generator is not None else agent.device
        x = torch.randn(agent.shape[0], self.cfg.chunk, self.cfg.action_dim, generator=generator,
                        device=where).to(agent.device)
        for t in scheduler.timesteps:
            steps = torch.full((x.shape[0],), int(t), device=x.device)
            eps = self.denoiser(feats, steps, x, state)  # fp32: bf16 makes the small MLP slower on CPU
            # DDPM draws its step noise from `generator` (diffusers moves CPU draws to the sample's device);
            # DDIM with eta=0 draws none
            x = scheduler.step(eps, int(t), x, generator=generator).prev_sample
        return self.action_norm.unnormalize(x.clamp(-1, 1))
