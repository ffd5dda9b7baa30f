"""Trainable visual towers: torchvision ResNets, CLIP's modified ResNet-50, and a small CNN for CPUs.

Every tower takes float images (N, 3, H, W) already normalised and returns (N, dim) raw embeddings in the
text tower's dimension (a linear projection is added where the backbone's width differs).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torchvision
from safetensors.torch import load_file
from torch import nn

from robomutual.encoders.checkpoints import load_strict, read_clip_state_dict, subset
from robomutual.errors import InputError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
RESNETS = {"resnet18": torchvision.models.resnet18, "resnet34": torchvision.models.resnet34,
           "resnet50": torchvision.models.resnet50}
VISUAL_TOWERS = (*RESNETS, "clip-rn50", "small-cnn")


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} does not exist")
    if path.suffix == ".safetensors":
        return load_file(str(path))
    obj = torch.load(str(path), map_location="cpu", weights_only=True)
    if not isinstance(obj, dict):
        raise InputError(f"{path} holds a {type(obj).__name__}, not a state dict")
    return obj


class VisualTower(nn.Module):
    """Backbone + projection; ``mean`` / ``std`` say how inputs must be normalised."""

    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD

    def __init__(self, backbone: nn.Module, features: int, dim: int) -> None:
        super().__init__()
        self.backbone = backbone
        self.proj = nn.Identity() if features == dim else nn.Linear(features, dim)
        self.dim = dim

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.proj(self.backbone(images))


def resnet_tower(arch: str, dim: int, weights: str | Path | None = None) -> VisualTower:
    """A torchvision ResNet (random init, or its backbone weights from a local torchvision state dict)."""
    net = RESNETS[arch](weights=None)
    if weights is not None:
        state = {k: v for k, v in read_state_dict(weights).items() if not k.startswith("fc.")}
        net.fc = nn.Identity()
        load_strict(net, state, f"{weights} (torchvision {arch})")
    features = 512 if arch in ("resnet18", "resnet34") else 2048
    net.fc = nn.Identity()
    return VisualTower(net, features, dim)


class _SmallCNN(nn.Module):
    """Four stride-2 conv stages with GroupNorm (batch-size independent, so DDP equals one big batch)."""

    def __init__(self, width: int = 32) -> None:
        super().__init__()
        layers, c_in = [], 3
        for c_out in (width, 2 * width, 4 * width, 8 * width):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GroupNorm(8, c_out), nn.SiLU()]
            c_in = c_out
        self.net = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.features = c_in

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def small_cnn_tower(dim: int, width: int = 32) -> VisualTower:
    cnn = _SmallCNN(width)
    return VisualTower(cnn, cnn.features, dim)


class CLIPVisualTower(VisualTower):
    mean, std = CLIP_MEAN, CLIP_STD


def clip_visual_tower(model_cfg: dict, dim: int, checkpoint: str | Path | None = None) -> CLIPVisualTower:
    """CLIP's ModifiedResNet (RN50 by default), weights from an OpenAI / open_clip / DecisionNCE file."""
    import open_clip

    vision = open_clip.model._build_vision_tower(model_cfg["embed_dim"], model_cfg["vision_cfg"])
    if checkpoint is not None:
        state, layout = read_clip_state_dict(checkpoint)
        load_strict(vision, subset(state, "visual."), f"{checkpoint} ({layout} layout, visual tower)")
    return CLIPVisualTower(vision, int(model_cfg["embed_dim"]), dim)
