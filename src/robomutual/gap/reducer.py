"""``GapReducer``: the whole goal-embedding path between the cache and the policy's FiLM layers.

cached embedding -> collapse (per modality) -> L2-normalise -> corrupt (training mode only) -> unit vector.

It is an ``nn.Module`` so that its statistics travel as buffers inside whatever model owns it, and it can
also be saved on its own as a directory (``gap_config.json`` + ``gap_stats.safetensors``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from robomutual.encoders.identity import EncoderIdentity
from robomutual.errors import InputError
from robomutual.gap.checks import check_alpha, check_std
from robomutual.gap.ops import cosine_noise, gaussian_noise, l2_normalize
from robomutual.gap.stats import GapStats
from robomutual.tensor_checks import check_embeddings

Collapse = Literal["none", "centralize", "delete", "both"]
Corrupt = Literal["none", "cosine", "gaussian"]
Modality = Literal["visual", "text"]
COLLAPSES = ("none", "centralize", "delete", "both")
CORRUPTS = ("none", "cosine", "gaussian")
MODALITIES = ("visual", "text")


@dataclass
class GapConfig:
    """How to close the modality gap: collapse both modalities' embeddings, corrupt the training goals.

    (Each field's comment is its --help line; the field names are kept out of this docstring because draccus
    reads a line starting with a field's name as that field's definition.)
    """

    # none | centralize (subtract each modality's mean) | delete (drop the dimensions with the largest mean
    # difference: delete_k of them if set, else delete_fraction of the dimension) | both (centralize, then delete)
    collapse: str = "centralize"
    # delete / both: how many dimensions to drop; default: delete_fraction of the embedding's dimension.
    delete_k: int | None = None
    # delete / both without delete_k: this share of the dimensions, rounded, at least one (the paper: 80 / 1024).
    delete_fraction: float = 80 / 1024
    # Noise on training goals only: none | cosine (cosine-similarity noise, alpha) | gaussian (gaussian_std).
    corrupt: str = "cosine"
    # cosine noise: each noisy goal's cosine with its clean self is drawn from U[alpha, 1].
    alpha: float = 0.2
    # gaussian noise: standard deviation of the noise added to each dimension of the unit goal (then renormalised).
    gaussian_std: float = 0.1

    def __post_init__(self) -> None:
        if self.collapse not in COLLAPSES:
            raise InputError(f"collapse={self.collapse!r} is not one of {COLLAPSES}")
        if self.corrupt not in CORRUPTS:
            raise InputError(f"corrupt={self.corrupt!r} is not one of {CORRUPTS}")
        if self.delete_k is not None and (isinstance(self.delete_k, bool) or int(self.delete_k) < 1):
            raise InputError(f"delete_k={self.delete_k!r} must be >= 1 (or unset: delete_fraction of the dimension)")
        if not 0.0 < float(self.delete_fraction) < 1.0:
            raise InputError(f"delete_fraction={self.delete_fraction!r} must be in (0, 1): the share of the "
                             "embedding's dimensions that `delete` removes")
        check_alpha(self.alpha)
        check_std(self.gaussian_std)

    def deleted_count(self, dim: int) -> int:
        """How many of ``dim`` dimensions ``delete`` removes: ``delete_k``, else ``delete_fraction`` x ``dim``."""
        if self.delete_k is not None:
            return int(self.delete_k)
        return max(1, round(float(self.delete_fraction) * dim))

    @property
    def centralizes(self) -> bool:
        return self.collapse in ("centralize", "both")

    @property
    def deletes(self) -> bool:
        return self.collapse in ("delete", "both")


class GapReducer(nn.Module):
    """Collapse, corrupt and normalise goal embeddings of either modality."""

    def __init__(self, config: GapConfig, stats: GapStats) -> None:
        super().__init__()
        self.config = config
        self.stats = stats
        dim = stats.dim
        # the k actually used (0 when nothing is deleted): reports and checkpoints' metadata read it here
        self.delete_k = config.deleted_count(dim) if config.deletes else 0
        deleted = stats.top_gap_dims(self.delete_k) if config.deletes else torch.zeros(0, dtype=torch.long)
        keep = torch.ones(dim, dtype=torch.bool)
        keep[deleted] = False
        # Buffers, so the statistics move with .to(device) and live in the owner's state_dict.
        self.register_buffer("visual_mean", stats.visual_mean.detach().clone().float())
        self.register_buffer("text_mean", stats.text_mean.detach().clone().float())
        self.register_buffer("keep_mask", keep)

    @property
    def input_dim(self) -> int:
        return self.stats.dim

    @property
    def output_dim(self) -> int:
        return int(self.keep_mask.sum())

    @property
    def encoder(self) -> EncoderIdentity | None:
        return self.stats.encoder

    def collapse(self, x: torch.Tensor, modality: Modality) -> torch.Tensor:
        """Collapse only (no normalisation, no noise): centralize and/or delete per the config."""
        if modality not in MODALITIES:
            raise InputError(f"modality={modality!r} must be one of {MODALITIES}")
        check_embeddings(x, f"{modality} embeddings", dim=self.input_dim)
        if self.config.centralizes:
            mean = self.visual_mean if modality == "visual" else self.text_mean
            x = x - mean.to(dtype=x.dtype)
        if self.config.deletes:
            x = x[:, self.keep_mask]
        return x

    def forward(self, x: torch.Tensor, modality: Modality, generator: torch.Generator | None = None) -> torch.Tensor:
        """Unit-norm goal vectors of shape (N, output_dim); noise only when ``self.training``."""
        z = l2_normalize(self.collapse(x, modality))
        if self.training and self.config.corrupt == "cosine":
            z = cosine_noise(z, self.config.alpha, generator=generator)
        elif self.training and self.config.corrupt == "gaussian":
            z = gaussian_noise(z, self.config.gaussian_std, generator=generator)
        return z

    def save(self, directory: str | Path) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        (directory / "gap_config.json").write_text(json.dumps(asdict(self.config), indent=2, sort_keys=True) + "\n")
        self.stats.save(directory / "gap_stats.safetensors")
        return directory

    @classmethod
    def load(cls, directory: str | Path, expected_encoder: EncoderIdentity | None = None) -> GapReducer:
        directory = Path(directory)
        config_path = directory / "gap_config.json"
        if not config_path.is_file():
            raise FileNotFoundError(f"{config_path} does not exist; save the reducer with GapReducer.save({directory})")
        config = GapConfig(**json.loads(config_path.read_text()))
        stats = GapStats.load(directory / "gap_stats.safetensors", expected_encoder=expected_encoder)
        return cls(config, stats)
