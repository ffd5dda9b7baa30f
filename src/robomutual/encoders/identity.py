"""The identity of an encoder: what produced a set of embeddings.

Embeddings, gap statistics and policies all record the identity of the encoder whose space they live in,
so that mixing spaces (statistics from one encoder applied to embeddings of another) is an error instead
of a silent accuracy loss.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import asdict, dataclass

import torch

from robomutual.errors import IncompatibleError, InputError


@dataclass(frozen=True)
class EncoderIdentity:
    """Architecture name, embedding dimension and a checksum of the weights."""

    architecture: str
    dim: int
    checksum: str

    def __post_init__(self) -> None:
        if not self.architecture:
            raise InputError("EncoderIdentity.architecture is empty; name the encoder (for example 'minilm+resnet18')")
        if int(self.dim) < 1:
            raise InputError(f"EncoderIdentity.dim={self.dim} must be a positive embedding dimension")

    def to_dict(self) -> dict[str, object]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> EncoderIdentity:
        missing = {"architecture", "dim", "checksum"} - set(data)
        if missing:
            raise InputError(f"encoder identity {dict(data)!r} lacks the keys {sorted(missing)}")
        return cls(architecture=str(data["architecture"]), dim=int(data["dim"]), checksum=str(data["checksum"]))

    def require_same(self, other: EncoderIdentity, what: str) -> None:
        """Raise if ``other`` is a different encoder; ``what`` names the artefact being checked."""
        if self != other:
            raise IncompatibleError(
                f"{what} was produced by encoder {other.to_dict()} but the embeddings come from "
                f"{self.to_dict()}; recompute {what} with this encoder (for gap statistics: `robomutual gap fit`)"
            )


def weights_checksum(state_dict: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 (first 16 hex digits) over parameter names, dtypes, shapes and bytes, in sorted key order."""
    digest = hashlib.sha256()
    for key in sorted(state_dict):
        tensor = state_dict[key].detach().cpu().contiguous()
        digest.update(key.encode())
        digest.update(str(tensor.dtype).encode())
        digest.update(str(tuple(tensor.shape)).encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:16]
