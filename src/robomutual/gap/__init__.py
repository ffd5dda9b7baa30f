"""Training-free modality-gap reduction: statistics, collapse, corrupt, diagnostics and figures."""

from robomutual.gap.diagnostics import (
    class_prototypes,
    matched_cosine_stats,
    modality_gap_norm,
    retrieval_accuracy,
)
from robomutual.gap.ops import centralize, cosine_noise, delete_dims, gaussian_noise, l2_normalize
from robomutual.gap.reducer import GapConfig, GapReducer
from robomutual.gap.stats import GapStats, GapStatsAccumulator

__all__ = [
    "GapConfig",
    "GapReducer",
    "GapStats",
    "GapStatsAccumulator",
    "centralize",
    "class_prototypes",
    "cosine_noise",
    "delete_dims",
    "gaussian_noise",
    "l2_normalize",
    "matched_cosine_stats",
    "modality_gap_norm",
    "retrieval_accuracy",
]
