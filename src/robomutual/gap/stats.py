"""Per-modality statistics of an embedding space: the means that collapse needs.

``GapStats.fit`` takes two in-memory tensors; ``GapStatsAccumulator`` takes any number of batches of either
modality for data that does not fit in memory, and both give the same result (sums are kept in float64).
A statistics file records the encoder identity so that it can never be applied to another encoder's space.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from robomutual.encoders.identity import EncoderIdentity
from robomutual.errors import IncompatibleError, InputError
from robomutual.tagged_file import read_tagged, write_tagged
from robomutual.tensor_checks import check_embeddings

FORMAT_KEY = "robomutual.gap_stats"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class GapStats:
    """Mean visual and text embedding of one encoder's space, and how many embeddings each mean covers."""

    visual_mean: torch.Tensor
    text_mean: torch.Tensor
    count_visual: int
    count_text: int
    encoder: EncoderIdentity | None = None

    def __post_init__(self) -> None:
        for name in ("visual_mean", "text_mean"):
            v = getattr(self, name)
            if not isinstance(v, torch.Tensor) or v.ndim != 1 or not v.is_floating_point():
                raise InputError(f"GapStats.{name} must be a floating (D,) tensor, got {getattr(v, 'shape', v)}")
            if not bool(torch.isfinite(v).all()):
                raise InputError(f"GapStats.{name} contains NaN or inf")
        if self.visual_mean.shape != self.text_mean.shape:
            raise InputError(
                f"visual_mean {tuple(self.visual_mean.shape)} and text_mean {tuple(self.text_mean.shape)} differ in shape"
            )
        for name in ("count_visual", "count_text"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"GapStats.{name}={getattr(self, name)} must be >= 1: a mean of nothing is undefined")
        if self.encoder is not None and self.encoder.dim != self.dim:
            raise IncompatibleError(f"statistics have dimension {self.dim} but their encoder says {self.encoder.dim}")

    @property
    def dim(self) -> int:
        return int(self.visual_mean.shape[0])

    @property
    def gap(self) -> torch.Tensor:
        """visual_mean - text_mean, the constant offset between the two clusters."""
        return self.visual_mean - self.text_mean

    @classmethod
    def fit(cls, visual: torch.Tensor, text: torch.Tensor, encoder: EncoderIdentity | None = None) -> GapStats:
        """Statistics from all visual (N, D) and text (M, D) embeddings at once."""
        acc = GapStatsAccumulator(dim=check_embeddings(visual, "visual").shape[1], encoder=encoder)
        acc.update_visual(visual)
        acc.update_text(text)
        return acc.finalize()

    def top_gap_dims(self, k: int) -> torch.Tensor:
        """Indices of the ``k`` dimensions with the largest |visual_mean - text_mean|, largest first."""
        if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < self.dim:
            raise InputError(f"k={k!r} must be an integer in [0, {self.dim}): at least one dimension must remain")
        # stable sort so that ties resolve to the lower index, identically on every run
        order = torch.sort(self.gap.abs(), descending=True, stable=True).indices
        return order[:k]

    def check_compatible(self, dim: int, encoder: EncoderIdentity | None = None) -> None:
        """Raise unless these statistics belong to embeddings of dimension ``dim`` from ``encoder``."""
        if dim != self.dim:
            raise IncompatibleError(
                f"gap statistics have dimension {self.dim} but the embeddings have dimension {dim}; "
                "fit the statistics with `robomutual gap fit` on embeddings of this encoder"
            )
        if encoder is not None and self.encoder is not None:
            encoder.require_same(self.encoder, "the gap statistics")

    def to_metadata(self) -> dict[str, object]:
        return {
            "format_version": FORMAT_VERSION,
            "dim": self.dim,
            "count_visual": int(self.count_visual),
            "count_text": int(self.count_text),
            "encoder": self.encoder.to_dict() if self.encoder is not None else None,
        }

    def save(self, path: str | Path) -> Path:
        """Write a safetensors file; the JSON metadata (dim, counts, encoder identity) is in its header."""
        return write_tagged(path, {"visual_mean": self.visual_mean, "text_mean": self.text_mean}, FORMAT_KEY,
                            self.to_metadata())

    @classmethod
    def load(cls, path: str | Path, expected_encoder: EncoderIdentity | None = None) -> GapStats:
        """Read a file written by ``save``; with ``expected_encoder``, refuse statistics of another encoder."""
        path = Path(path)
        tensors, meta = read_tagged(path, FORMAT_KEY, FORMAT_VERSION, ("visual_mean", "text_mean"),
                                    "gap statistics file", "`robomutual gap fit --embeddings=...`")
        encoder = EncoderIdentity.from_dict(meta["encoder"]) if meta.get("encoder") else None
        stats = cls(tensors["visual_mean"], tensors["text_mean"], int(meta["count_visual"]), int(meta["count_text"]), encoder)
        if stats.dim != int(meta["dim"]):
            raise InputError(f"{path} says dim={meta['dim']} but its means have dimension {stats.dim}")
        if expected_encoder is not None:
            if encoder is None:
                raise IncompatibleError(f"{path} records no encoder identity, so it cannot be checked against {expected_encoder}")
            expected_encoder.require_same(encoder, f"the gap statistics in {path}")
        return stats


class GapStatsAccumulator:
    """Streaming form of ``GapStats.fit``: feed batches of either modality, then ``finalize``."""

    def __init__(self, dim: int, encoder: EncoderIdentity | None = None) -> None:
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise InputError(f"dim={dim!r} must be a positive integer")
        if encoder is not None and encoder.dim != dim:
            raise IncompatibleError(f"accumulator dim={dim} differs from the encoder's dimension {encoder.dim}")
        self.dim = dim
        self.encoder = encoder
        self._sum = {"visual": torch.zeros(dim, dtype=torch.float64), "text": torch.zeros(dim, dtype=torch.float64)}
        self._count = {"visual": 0, "text": 0}
        self._dtype = torch.float32

    def _update(self, modality: str, batch: torch.Tensor) -> None:
        check_embeddings(batch, f"{modality} batch", dim=self.dim)
        self._sum[modality] += batch.detach().to(device="cpu", dtype=torch.float64).sum(dim=0)
        self._count[modality] += int(batch.shape[0])
        self._dtype = batch.dtype

    def update_visual(self, batch: torch.Tensor) -> None:
        self._update("visual", batch)

    def update_text(self, batch: torch.Tensor) -> None:
        self._update("text", batch)

    def finalize(self) -> GapStats:
        for modality, count in self._count.items():
            if count == 0:
                raise InputError(f"no {modality} embeddings were given; both modalities are needed to fit gap statistics")
        means = {m: (self._sum[m] / self._count[m]).to(self._dtype) for m in self._sum}
        return GapStats(means["visual"], means["text"], self._count["visual"], self._count["text"], self.encoder)
