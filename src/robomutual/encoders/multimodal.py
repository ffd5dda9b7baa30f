"""``MultimodalEncoder``: a frozen text tower and a trainable visual tower in one embedding space.

A visual goal is the difference of two frame embeddings, ``phi_V(last) - phi_V(first)`` (DecisionNCE). An
encoder is saved as a directory: ``config.json`` (its ``EncoderConfig`` and identity) and
``model.safetensors`` (the visual tower). The frozen text tower is rebuilt from its source on load and its
checksum compared with the recorded one, so a changed text model is an error, not a silent drift.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from robomutual.encoders.checkpoints import load_strict
from robomutual.encoders.identity import EncoderIdentity, weights_checksum
from robomutual.encoders.text import CLIPTextTower, MiniLMTextTower, TextTower
from robomutual.encoders.visual import (
    RESNETS,
    VISUAL_TOWERS,
    VisualTower,
    clip_visual_tower,
    resnet_tower,
    small_cnn_tower,
)
from robomutual.errors import IncompatibleError, InputError
from robomutual.presets import records_explicit_fields

TEXT_TOWERS = ("minilm", "clip")
CLIP_INPUT_SIZE = 224  # CLIP's attention pool has positional embeddings for 7x7 features only


@records_explicit_fields
@dataclass
class EncoderConfig:
    """Which towers, at which input size, with which weights."""

    # minilm (all-MiniLM-L6-v2 from its PyPI package, 384-d) | clip (CLIP text transformer, needs clip_checkpoint)
    text: str = "minilm"
    # resnet18 | resnet34 | resnet50 | clip-rn50 | small-cnn
    visual: str = "resnet18"
    # Frames are resized to this square size before the visual tower (224 for clip-rn50).
    image_size: int = 96
    # OpenAI CLIP TorchScript / open_clip state dict / DecisionNCE checkpoint for the clip towers.
    clip_checkpoint: str | None = None
    # open_clip model config name for the clip towers; OpenAI and DecisionNCE RN50 weights use QuickGELU.
    clip_model: str = "RN50"
    # QuickGELU activations in the clip towers (what OpenAI's and DecisionNCE's RN50 weights were trained with).
    quick_gelu: bool = True
    # torchvision state dict for the resnet backbones (random init when empty).
    visual_weights: str | None = None
    # Channels of the first stage of `small-cnn` (a multiple of 8; the tests' toy tower).
    small_cnn_width: int = 32

    def __post_init__(self) -> None:
        if self.text not in TEXT_TOWERS:
            raise InputError(f"text={self.text!r} is not one of {TEXT_TOWERS}")
        if self.visual not in VISUAL_TOWERS:
            raise InputError(f"visual={self.visual!r} is not one of {VISUAL_TOWERS}")
        if self.text == "clip" and not self.clip_checkpoint:
            raise InputError("text='clip' needs --encoder.clip_checkpoint=<local CLIP/DecisionNCE weights file>")
        if self.visual == "clip-rn50" and self.image_size != CLIP_INPUT_SIZE:
            raise InputError(f"visual='clip-rn50' needs image_size={CLIP_INPUT_SIZE}, got {self.image_size}")
        if not 32 <= int(self.image_size) <= 512:
            raise InputError(f"image_size={self.image_size} must be between 32 and 512")
        if self.visual == "small-cnn" and (int(self.small_cnn_width) < 8 or int(self.small_cnn_width) % 8):
            raise InputError(f"small_cnn_width={self.small_cnn_width} must be a positive multiple of 8 "
                             "(its GroupNorm layers use 8 groups)")

    @property
    def architecture(self) -> str:
        return f"{self.text}+{self.visual}@{self.image_size}"


def _clip_cfg(name: str) -> dict:
    import open_clip

    cfg = open_clip.get_model_config(name)
    if cfg is None:
        raise InputError(f"open_clip has no model config {name!r}")
    return cfg


def build_text_tower(cfg: EncoderConfig) -> TextTower:
    if cfg.text == "minilm":
        return MiniLMTextTower()
    return CLIPTextTower(_clip_cfg(cfg.clip_model), cfg.clip_checkpoint, cfg.quick_gelu, name=f"clip-{cfg.clip_model}")


def build_visual_tower(cfg: EncoderConfig, dim: int) -> VisualTower:
    if cfg.visual in RESNETS:
        return resnet_tower(cfg.visual, dim, cfg.visual_weights)
    if cfg.visual == "small-cnn":
        return small_cnn_tower(dim, cfg.small_cnn_width)
    return clip_visual_tower(_clip_cfg(cfg.clip_model), dim, cfg.clip_checkpoint)


class MultimodalEncoder(nn.Module):
    def __init__(self, config: EncoderConfig, text_tower: TextTower | None = None,
                 visual_tower: VisualTower | None = None) -> None:
        super().__init__()
        self.config = config
        self.text_tower = (text_tower or build_text_tower(config)).freeze()
        self.dim = self.text_tower.dim
        self.visual_tower = visual_tower or build_visual_tower(config, self.dim)
        if self.visual_tower.dim != self.dim:
            raise IncompatibleError(f"visual tower dim {self.visual_tower.dim} != text tower dim {self.dim}")
        self.register_buffer("pixel_mean", torch.tensor(self.visual_tower.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(self.visual_tower.std).view(1, 3, 1, 1), persistent=False)
        self._text_checksum: str | None = None

    # --- identity ------------------------------------------------------------------------------------
    @property
    def text_checksum(self) -> str:
        if self._text_checksum is None:
            self._text_checksum = weights_checksum(self.text_tower.state_dict())
        return self._text_checksum

    @property
    def identity(self) -> EncoderIdentity:
        """Architecture, dimension, and a checksum over both towers' weights (changes as the visual tower trains)."""
        visual = weights_checksum(self.visual_tower.state_dict())
        return EncoderIdentity(self.config.architecture, self.dim, f"{self.text_checksum[:8]}{visual[:8]}")

    # --- encoding ------------------------------------------------------------------------------------
    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (N, H, W, 3) or float (N, 3, H, W) in [0, 1] -> normalised (N, 3, S, S) at the tower's size."""
        if not isinstance(images, torch.Tensor):
            images = torch.as_tensor(images)
        if images.ndim != 4:
            raise InputError(f"images must be a batch (N, H, W, 3) uint8 or (N, 3, H, W) float, got {tuple(images.shape)}")
        if images.dtype == torch.uint8:
            if images.shape[-1] != 3:
                raise InputError(f"uint8 images must be (N, H, W, 3), got {tuple(images.shape)}")
            images = images.permute(0, 3, 1, 2).float() / 255.0
        elif not images.is_floating_point() or images.shape[1] != 3:
            raise InputError(f"float images must be (N, 3, H, W) in [0, 1], got {images.dtype} {tuple(images.shape)}")
        images = images.to(self.pixel_mean.device)
        size = self.config.image_size
        if images.shape[-2:] != (size, size):
            images = F.interpolate(images, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
        return (images - self.pixel_mean) / self.pixel_std

    def encode_frames(self, images: torch.Tensor) -> torch.Tensor:
        return self.visual_tower(self.preprocess(images))

    def encode_visual_goal(self, first: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
        """phi_V(last) - phi_V(first), both frames in one forward pass."""
        if first.shape != last.shape:
            raise InputError(f"first {tuple(first.shape)} and last {tuple(last.shape)} frames differ in shape")
        emb = self.encode_frames(torch.cat([first, last]))
        return emb[first.shape[0]:] - emb[: first.shape[0]]

    def encode_text(self, texts: list[str]) -> torch.Tensor:
        return self.text_tower(texts).to(self.pixel_mean.device)

    # --- persistence ---------------------------------------------------------------------------------
    def save(self, directory: str | Path) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu().contiguous() for k, v in self.visual_tower.state_dict().items()}
        tmp = directory / "model.safetensors.tmp"
        save_file(state, str(tmp))
        tmp.replace(directory / "model.safetensors")
        meta = {"config": asdict(self.config), "identity": self.identity.to_dict(), "text_checksum": self.text_checksum}
        (directory / "config.json").write_text(json.dumps(meta, indent=2) + "\n")
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> MultimodalEncoder:
        directory = Path(directory)
        config_path, weights_path = directory / "config.json", directory / "model.safetensors"
        for path in (config_path, weights_path):
            if not path.is_file():
                raise FileNotFoundError(f"{path} does not exist: {directory} is not a saved encoder "
                                        "(MultimodalEncoder.save or `robomutual pretrain` write one)")
        meta = json.loads(config_path.read_text())
        cfg = EncoderConfig(**meta["config"])
        # build with random visual weights (not the backbone's init file): the saved tower replaces them
        encoder = cls(EncoderConfig(**{**meta["config"], "visual_weights": None, "clip_checkpoint": cfg.clip_checkpoint}))
        encoder.config = cfg
        if encoder.text_checksum != meta["text_checksum"]:
            raise IncompatibleError(f"the text tower built for {directory} has checksum {encoder.text_checksum}, but the "
                                    f"encoder was saved with {meta['text_checksum']}: the text model changed")
        load_strict(encoder.visual_tower, load_file(str(weights_path)), str(weights_path))
        recorded = EncoderIdentity.from_dict(meta["identity"])
        if encoder.identity != recorded:
            raise IncompatibleError(f"{directory}: loaded encoder identity {encoder.identity} != recorded {recorded}")
        return encoder
