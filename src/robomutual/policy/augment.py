"""Image augmentation of a training batch (uint8 (B, H, W, 3) in, same out).

- ``shift``: pad by 1/16 of the size (edge pixels repeated) and crop back at a random offset per sample (DrQ);
  cheap enough for CPU training.
- ``rrc``: the official recipe, RandomResizedCrop(scale 0.75-1) and ColorJitter(0.2, 0.8-1.2, 0.8-1.2, 0.1)
  per sample.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
import torchvision.transforms.v2 as T


def random_shift(images: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    b, h, w, _ = images.shape
    pad = max(1, h // 16)
    x = F.pad(images.permute(0, 3, 1, 2).float(), (pad, pad, pad, pad), mode="replicate")
    offsets = torch.randint(0, 2 * pad + 1, (b, 2), generator=generator)
    out = torch.stack([x[i, :, dy:dy + h, dx:dx + w] for i, (dy, dx) in enumerate(offsets.tolist())])
    return out.to(torch.uint8).permute(0, 2, 3, 1)


_RRC = T.Compose([T.RandomResizedCrop(128, scale=(0.75, 1.0), antialias=True),
                  T.ColorJitter(brightness=0.2, contrast=(0.8, 1.2), saturation=(0.8, 1.2), hue=0.1)])


def random_resized_crop_jitter(images: torch.Tensor) -> torch.Tensor:
    size = images.shape[1]
    _RRC.transforms[0].size = (size, size)
    chw = images.permute(0, 3, 1, 2)
    return torch.stack([_RRC(img) for img in chw]).permute(0, 2, 3, 1).contiguous()


def augment(images: torch.Tensor, kind: str, generator: torch.Generator | None = None) -> torch.Tensor:
    if kind == "shift":
        return random_shift(images, generator)
    if kind == "rrc":
        return random_resized_crop_jitter(images)  # torchvision draws from torch's global generator
    return images
