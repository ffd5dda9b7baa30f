"""The policy's networks: a FiLM-conditioned image encoder per camera view and an IDQL-style residual MLP denoiser.

Image encoders: torchvision ResNet18/34 with FiLM after every block (the official recipe), or ``FiLMConvNet``,
a four-stage CNN for CPUs that keeps the spatial layout of its last feature map (flattened, not pooled), since
where a small goal marker is in the image is what reach and pick-place need; or ``FrozenTower`` +
``FrozenViewHead``: the pretrained encoder's own ResNet, frozen and cut after a stage (its features computed once
per training frame and cached), with a trainable head per view.
"""

from __future__ import annotations

import math

import torch
import torchvision
from torch import nn
from torchvision.models.resnet import BasicBlock

from robomutual.policy.configuration import FROZEN_LAYERS, PolicyConfig


class FiLM(nn.Module):
    """cond -> (gamma, beta) per channel; the last layer starts at zero so FiLM begins as the identity."""

    def __init__(self, cond_dim: int, channels: int, hidden_mult: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(cond_dim, hidden_mult * channels), nn.Mish(),
                                 nn.Linear(hidden_mult * channels, 2 * channels))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, h: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.net(cond).to(h.dtype).chunk(2, dim=-1)
        return h * (1 + gamma[:, :, None, None]) + beta[:, :, None, None]


class FiLMResNet(nn.Module):
    """torchvision ResNet18/34 with FiLM after every residual block (8 blocks in ResNet18, 16 in ResNet34).

    The goal enters only through FiLM, as in the official implementation. Output: (N, 512) average-pooled features.
    """

    def __init__(self, arch: str, cond_dim: int, hidden_mult: int = 4) -> None:
        super().__init__()
        net = getattr(torchvision.models, arch)(weights=None)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
        self.blocks = nn.ModuleList(b for layer in (net.layer1, net.layer2, net.layer3, net.layer4) for b in layer)
        self.films = nn.ModuleList(FiLM(cond_dim, b.conv2.out_channels if isinstance(b, BasicBlock)
                                        else b.conv3.out_channels, hidden_mult) for b in self.blocks)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.out_dim = 512

    def forward(self, image: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.stem(image)
        for block, film in zip(self.blocks, self.films, strict=True):
            h = film(block(h), cond)
        return self.pool(h).flatten(1)


class FiLMConvNet(nn.Module):
    """Four stages of two 3x3 convolutions (the first with stride 2), BatchNorm, ReLU, FiLM after each stage.

    The last feature map (widths[-1] x S/16 x S/16) is flattened and projected to ``out_dim``, so the features
    keep where things are. BatchNorm and ReLU, not GroupNorm and Mish: on a CPU the latter two took half of
    a training step (GroupNorm's backward 22%, Mish 30% in a profile of batch 64 at 64 px).
    """

    def __init__(self, cond_dim: int, image_size: int, widths: tuple[int, ...] = (32, 64, 128, 256),
                 hidden_mult: int = 4, out_dim: int = 512) -> None:
        super().__init__()
        if image_size % 2 ** len(widths):
            raise ValueError(f"image_size={image_size} must be divisible by {2 ** len(widths)} for {len(widths)} stages")
        stages, films, c_in = [], [], 3
        for c in widths:
            stages.append(nn.Sequential(nn.Conv2d(c_in, c, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(c),
                                        nn.ReLU(inplace=True), nn.Conv2d(c, c, 3, padding=1, bias=False),
                                        nn.BatchNorm2d(c), nn.ReLU(inplace=True)))
            films.append(FiLM(cond_dim, c, hidden_mult))
            c_in = c
        self.stages, self.films = nn.ModuleList(stages), nn.ModuleList(films)
        side = image_size // 2 ** len(widths)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(c_in * side * side, out_dim), nn.LayerNorm(out_dim), nn.ReLU())
        self.out_dim = out_dim

    def forward(self, image: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = image
        for stage, film in zip(self.stages, self.films, strict=True):
            h = film(stage(h), cond)
        return self.head(h)


class FrozenTower(nn.Module):
    """A torchvision ResNet (the encoder's visual tower) cut after ``layer``, frozen, its map flattened.

    Always in eval mode (BatchNorm keeps the encoder's running statistics) and without gradients, so that features
    computed once per training frame are exactly what the tower computes when the policy acts.
    """

    def __init__(self, arch: str, layer: str) -> None:
        super().__init__()
        if layer not in FROZEN_LAYERS:
            raise ValueError(f"frozen_layer={layer!r} is not one of {FROZEN_LAYERS}")
        net = getattr(torchvision.models, arch)(weights=None)
        # torchvision's ResNet children in forward order, up to the cut (layer2 | layer3 | layer4)
        self.parts = ["conv1", "bn1", "relu", "maxpool", "layer1", *FROZEN_LAYERS[:FROZEN_LAYERS.index(layer) + 1]]
        self.net = nn.Sequential(*(getattr(net, name) for name in self.parts))
        self.requires_grad_(False)
        self.train(False)

    def train(self, mode: bool = True) -> FrozenTower:
        return super().train(False)

    def load_backbone(self, backbone: nn.Module) -> None:
        """Copy the weights of a torchvision ResNet of the same architecture (the encoder's tower backbone)."""
        for target, name in zip(self.net, self.parts, strict=True):
            target.load_state_dict(getattr(backbone, name).state_dict())

    @torch.no_grad()
    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.net(image).flatten(1).float()

    def output_shape(self, image_size: int) -> tuple[int, int, int]:
        """(channels, height, width) of the map at ``image_size`` (flattened channel-major by ``forward``)."""
        with torch.no_grad():
            return tuple(self.net(torch.zeros(1, 3, image_size, image_size)).shape[1:])


class FrozenViewHead(nn.Module):
    """Cached frozen features -> standardise (statistics of the training frames) -> [FiLM of the map's channels by the
    goal] -> Linear -> LayerNorm -> FiLM by the goal -> ReLU. FiLM layers start at zero (the identity), like the
    convolutional encoders'."""

    def __init__(self, map_shape: tuple[int, int, int], cond_dim: int, hidden_mult: int, out_dim: int,
                 map_film: bool = False) -> None:
        super().__init__()
        in_dim = map_shape[0] * map_shape[1] * map_shape[2]
        self.channels = map_shape[0]
        self.map_film = FiLM(cond_dim, self.channels, hidden_mult) if map_film else None
        self.register_buffer("feature_mean", torch.zeros(in_dim))
        self.register_buffer("feature_std", torch.ones(in_dim))
        self.proj = nn.Sequential(nn.Linear(in_dim, out_dim), nn.LayerNorm(out_dim))
        self.film = FiLM(cond_dim, out_dim, hidden_mult)  # on the projected vector, as a (B, out_dim, 1, 1) map
        self.out_dim = out_dim

    @torch.no_grad()
    def fit_standardization(self, features: torch.Tensor, batch: int = 4096) -> None:
        """Per-feature mean and std (+1e-3, for features that are 0 on every frame) of ``features`` (N, in_dim)."""
        total = torch.zeros_like(self.feature_mean, dtype=torch.float64)
        squares = torch.zeros_like(total)
        for start in range(0, len(features), batch):
            x = features[start:start + batch].to(total.device).double()
            total += x.sum(0)
            squares += x.pow(2).sum(0)
        mean = total / len(features)
        var = (squares / len(features) - mean.pow(2)).clamp_min(0) * len(features) / max(1, len(features) - 1)
        self.feature_mean.copy_(mean.float())
        self.feature_std.copy_(var.sqrt().float() + 1e-3)

    def forward(self, features: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        x = (features.float() - self.feature_mean) / self.feature_std
        if self.map_film is not None:  # per channel, at every position of the map (flattened channel-major)
            x = self.map_film(x.view(len(x), self.channels, -1, 1), cond).flatten(1)
        h = self.film(self.proj(x)[:, :, None, None], cond).flatten(1)
        return torch.relu(h)


def image_encoder(cfg: PolicyConfig, cond_dim: int, frozen_shape: tuple[int, int, int] | None = None) -> nn.Module:
    """The per-view encoder the config names (``backbone``); ``frozen_shape``: the frozen tower's map shape."""
    if cfg.backbone == "frozen":
        return FrozenViewHead(frozen_shape, cond_dim, cfg.film_hidden_mult, cfg.feature_dim, cfg.frozen_map_film)
    if cfg.backbone == "convnet":
        return FiLMConvNet(cond_dim, cfg.image_size, tuple(cfg.conv_widths), cfg.film_hidden_mult, cfg.feature_dim)
    return FiLMResNet(cfg.backbone, cond_dim, cfg.film_hidden_mult)


class GoalProjection(nn.Module):
    """Unit goal vector -> Linear -> LayerNorm: every goal reaches FiLM at unit scale per feature from step 0.

    Without it the goal enters FiLM as a unit vector of 384 dims (entries ~0.05) through a default-initialised
    MLP, so its effect on the pre-activations starts about as small as the bias.
    """

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, out_dim), nn.LayerNorm(out_dim))

    def forward(self, goal: torch.Tensor) -> torch.Tensor:
        return self.net(goal)


class FourierTimeEmbedding(nn.Module):
    """Random Fourier features of the diffusion step, then an MLP (IDQL)."""

    def __init__(self, fourier_dim: int, std: float, out_dim: int) -> None:
        super().__init__()
        self.register_buffer("freqs", torch.randn(fourier_dim // 2) * std)
        self.mlp = nn.Sequential(nn.Linear(fourier_dim, out_dim), nn.Mish(), nn.Linear(out_dim, out_dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        angles = 2 * math.pi * t.float()[:, None] * self.freqs[None]
        return self.mlp(torch.cat([angles.cos(), angles.sin()], dim=-1))


class ResidualBlock(nn.Module):
    def __init__(self, width: int, expansion: int, dropout: float) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Dropout(dropout), nn.LayerNorm(width), nn.Linear(width, expansion * width), nn.Mish(),
                                 nn.Linear(expansion * width, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


class ResidualMLPDenoiser(nn.Module):
    """eps(features, time, noisy chunk, state[, goal]): residual MLP (IDQL's LN-ResNet).

    ``goal_dim`` > 0 adds the (projected) goal to the input: a direct path from the prompt to the actions,
    beside FiLM, for the first steps of an episode where the images of two tasks are identical. With
    ``noisy_input`` false (the regression head) the network reads neither a time nor a noisy chunk: it maps the
    observation and goal to the chunk itself.
    """

    def __init__(self, cfg: PolicyConfig, feature_dim: int, goal_dim: int = 0, noisy_input: bool = True) -> None:
        super().__init__()
        self.time = FourierTimeEmbedding(cfg.time_fourier_dim, cfg.time_fourier_std, cfg.time_dim) if noisy_input else None
        in_dim = feature_dim + cfg.state_dim + goal_dim
        if noisy_input:
            in_dim += cfg.time_dim + cfg.chunk * cfg.action_dim
        self.inp = nn.Linear(in_dim, cfg.mlp_width)
        self.blocks = nn.Sequential(*[ResidualBlock(cfg.mlp_width, cfg.mlp_expansion, cfg.dropout)
                                      for _ in range(cfg.mlp_blocks)])
        self.out = nn.Sequential(nn.Mish(), nn.Linear(cfg.mlp_width, cfg.chunk * cfg.action_dim))
        self.chunk, self.action_dim = cfg.chunk, cfg.action_dim

    def forward(self, features: torch.Tensor, t: torch.Tensor | None, noisy: torch.Tensor | None, state: torch.Tensor,
                goal: torch.Tensor | None = None) -> torch.Tensor:
        if (self.time is None) != (t is None) or (t is None) != (noisy is None):
            raise ValueError("a diffusion / flow network takes t and the noisy chunk; a regression network neither")
        parts = [features] + ([self.time(t), noisy.flatten(1)] if self.time is not None else []) + [state]
        x = torch.cat(parts + ([goal] if goal is not None else []), dim=-1)
        return self.out(self.blocks(self.inp(x))).view(-1, self.chunk, self.action_dim)
