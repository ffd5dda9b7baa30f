"""``RoboMutualPolicy``: observation + goal embedding -> action chunk, through the configured action head.

goal embedding (cache or encoder) -> GapReducer (collapse; corrupt when training; normalise) -> [goal dropout to
a learned null goal] -> [projection + LayerNorm] -> FiLM in both view encoders -> features ++ state [++ goal] ->
residual MLP -> the action head (``policy.heads``: DDPM / DDIM, flow matching, or chunk regression) over a chunk of
normalised actions.

With ``backbone='frozen'`` each view first passes through ``tower`` (the encoder's ResNet, frozen), whose output a
training run computes once per frame (``view_inputs``; batches then carry ``agent_features`` / ``wrist_features``
instead of images), and the view encoders are FiLM heads on those features.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from robomutual.encoders.visual import IMAGENET_MEAN, IMAGENET_STD
from robomutual.errors import InputError
from robomutual.gap.reducer import GapReducer
from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.heads import check_sampler, make_head
from robomutual.policy.networks import FrozenTower, GoalProjection, ResidualMLPDenoiser, image_encoder
from robomutual.policy.normalization import MinMax


class RoboMutualPolicy(nn.Module):
    def __init__(self, cfg: PolicyConfig, reducer: GapReducer, action_norm: MinMax, state_norm: MinMax) -> None:
        super().__init__()
        self.cfg = cfg
        self.reducer = reducer
        # bf16 autocast of the view encoders (and a frozen tower) when acting: the checkpoint's own setting until
        # Policy sets it from --bf16 (a run setting, not saved)
        self.inference_bf16 = cfg.acts_in_bf16
        self.action_norm, self.state_norm = action_norm, state_norm
        if action_norm.low.numel() != cfg.action_dim or state_norm.low.numel() != cfg.state_dim:
            raise InputError(f"normalisation has {action_norm.low.numel()} action / {state_norm.low.numel()} state dims, "
                             f"the config says {cfg.action_dim} / {cfg.state_dim}")
        cond = reducer.output_dim
        self.goal_proj = GoalProjection(cond, cfg.goal_proj_dim) if cfg.goal_proj_dim > 0 else nn.Identity()
        cond = cfg.goal_proj_dim or cond
        # the "no prompt" goal (a unit vector in the reduced space, learned through goal dropout)
        self.null_goal = nn.Parameter(F.normalize(torch.randn(reducer.output_dim), dim=0)) if cfg.goal_dropout > 0 else None
        self.tower = FrozenTower(cfg.frozen_arch, cfg.frozen_layer) if cfg.backbone == "frozen" else None
        frozen_shape = self.tower.output_shape(cfg.image_size) if self.tower is not None else None
        self.agent_encoder = image_encoder(cfg, cond, frozen_shape)
        # a single-view policy (a dataset with one camera) has no wrist encoder and ignores a wrist image it is given
        self.wrist_encoder = image_encoder(cfg, cond, frozen_shape) if cfg.wrist_view else None
        views = 2 if cfg.wrist_view else 1
        self.head = make_head(cfg)
        # named `denoiser` whatever the head (the regression head's reads no noise): checkpoints keep their keys
        self.denoiser = ResidualMLPDenoiser(cfg, views * self.agent_encoder.out_dim, cond if cfg.goal_to_denoiser else 0,
                                            noisy_input=self.head.noisy_input)
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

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

    def view_inputs(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3) -> what a view encoder takes: the normalised image, or the frozen tower's features."""
        x = self.prepare_images(images)
        if self.tower is None:
            return x
        # the features training caches stay fp32 (as the tower was run before); acting may autocast it (--bf16)
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=not self.training and self.inference_bf16):
            return self.tower(x).float()

    def batch_views(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """A training batch's view inputs: its cached frozen features where it has them, else from its images
        (the wrist's None for a single-view policy)."""
        if "agent_features" in batch:
            return batch["agent_features"], batch.get("wrist_features") if self.cfg.wrist_view else None
        return self.view_inputs(batch["agent"]), self.wrist_inputs(batch.get("wrist"))

    def wrist_inputs(self, wrist: torch.Tensor | None) -> torch.Tensor | None:
        """The wrist view's inputs, None for a single-view policy; a two-view policy refuses a missing wrist image."""
        if self.wrist_encoder is None:
            return None
        if wrist is None:
            raise InputError("this policy reads two views (agent + wrist) and got no wrist image "
                             "(observation 'wrist' / observation/wrist_image)")
        return self.view_inputs(wrist)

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

    def blind_goal(self, batch: int = 1) -> torch.Tensor:
        """The goal vector meaning "no prompt": the learned null goal, or zeros without goal dropout."""
        if self.null_goal is None:
            return torch.zeros(batch, self.reducer.output_dim, device=self.pixel_mean.device)
        return self.null_goal.detach()[None].expand(batch, -1).clone()

    def drop_goals(self, goal: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Training only: each row replaced by the null goal with probability ``goal_dropout``."""
        if self.null_goal is None or not self.training:
            return goal
        where = generator.device if generator is not None else goal.device
        drop = (torch.rand(goal.shape[0], generator=generator, device=where) < self.cfg.goal_dropout).to(goal.device)
        return torch.where(drop[:, None], self.null_goal.to(goal.dtype)[None], goal)

    def features(self, agent: torch.Tensor, wrist: torch.Tensor | None, cond: torch.Tensor) -> torch.Tensor:
        """The views' FiLM features from their ``view_inputs`` (``wrist`` None for a single-view policy); ``cond``
        is the projected goal (``project_goal``)."""
        with torch.autocast(agent.device.type, dtype=torch.bfloat16, enabled=self._bf16()):
            views = [self.agent_encoder(agent, cond)]
            if self.wrist_encoder is not None:
                views.append(self.wrist_encoder(wrist, cond))
            feats = torch.cat(views, dim=-1)
        return feats.float()

    def _bf16(self) -> bool:
        # bf16 autocast speeds training up 2x on AMX CPUs, but at batch 1 (acting) it is 2.6x slower than fp32:
        # training follows the config, acting `inference_bf16` (Policy sets it from --bf16: on GPUs by default)
        return self.cfg.bf16 if self.training else self.inference_bf16

    def project_goal(self, goal: torch.Tensor) -> torch.Tensor:
        return self.goal_proj(goal)

    def denoise(self, feats: torch.Tensor, t: torch.Tensor | None, noisy: torch.Tensor | None, state: torch.Tensor,
                cond: torch.Tensor) -> torch.Tensor:
        return self.denoiser(feats, t, noisy, state, cond if self.cfg.goal_to_denoiser else None)

    def predictor(self, feats: torch.Tensor, state: torch.Tensor, cond: torch.Tensor):
        """The network with its conditioning bound, as the head calls it: (t, noisy chunk) -> output."""
        return lambda t, noisy: self.denoise(feats, t, noisy, state, cond)

    # --- training ------------------------------------------------------------------------------------
    def compute_loss(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        """The head's loss on one batch: agent/wrist uint8 images, state, action chunk, goal embedding."""
        return self.per_sample_loss(batch, generator).mean()

    def per_sample_loss(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None,
                        goal: torch.Tensor | None = None) -> torch.Tensor:
        """(B,) the head's loss per sample (averaged over its noise draws); ``goal`` overrides the batch's goal with
        already reduced vectors."""
        if goal is None:
            goal = self.drop_goals(self.goal_vectors(batch["goal"], batch["goal_is_text"], generator), generator)
        cond = self.project_goal(goal)
        feats = self.features(*self.batch_views(batch), cond)
        x0 = self.action_norm.normalize(batch["actions"])
        state = self.state_norm.normalize(batch["state"])
        k = self.cfg.noise_samples
        if k > 1:
            # K noise draws per observation: the denoiser learns from K x the samples per image encoding (the costly
            # part of a step), and the encoder's gradient averages over K noise levels
            feats, state, cond, x0 = (x.repeat_interleave(k, 0) for x in (feats, state, cond, x0))
        return self.head.loss(self.predictor(feats, state, cond), x0, generator).view(-1, k).mean(1)

    def forward(self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> torch.Tensor:
        return self.compute_loss(batch, generator)

    # --- inference -----------------------------------------------------------------------------------
    @torch.no_grad()
    def sample_chunk(self, agent: torch.Tensor, wrist: torch.Tensor | None, state: torch.Tensor, goal: torch.Tensor,
                     sampler: str | None = None,
                     generator: torch.Generator | Sequence[torch.Generator] | None = None) -> torch.Tensor:
        """(B, chunk, action_dim) actions in the env's units; ``goal`` is already reduced (goal_vectors).

        ``generator`` may be one per row (a sequence of B): each row then draws its initial noise and its DDPM
        step noise from its own generator, in the order and shapes a batch of one draws them, so a row's
        chunk does not depend on the other rows of its batch (the policy server batches clients this way).
        ``sampler`` (ddpm | ddim) overrides the ddpm head's; other heads refuse it.
        """
        check_sampler(self.cfg, sampler)
        device = self.pixel_mean.device  # the model's: inputs come from numpy on the CPU
        agent, state, goal = agent.to(device), state.to(device), goal.to(device)
        wrist = None if wrist is None or self.wrist_encoder is None else wrist.to(device)
        if isinstance(generator, Sequence) and len(generator) != agent.shape[0]:
            raise InputError(f"{len(generator)} generators for a batch of {agent.shape[0]}: give one per row or one "
                             f"in all")
        cond = self.project_goal(goal)
        feats = self.features(self.view_inputs(agent), self.wrist_inputs(wrist), cond)
        state = self.state_norm.normalize(state)
        x = self.head.sample(self.predictor(feats, state, cond), agent.shape[0], (self.cfg.chunk, self.cfg.action_dim),
                             list(generator) if isinstance(generator, Sequence) else generator, agent.device, sampler)
        return self.action_norm.unnormalize(x.clamp(-1, 1))
