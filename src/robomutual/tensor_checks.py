"""Validation of embedding tensors, shared by the embedding cache (``robomutual.data``) and every gap operation
(``robomutual.gap``): a low module both import, so neither reaches into the other.

Each check raises ``InputError`` naming the argument, the bad value and the fix.
"""

from __future__ import annotations

import torch

from robomutual.errors import IncompatibleError, InputError


def check_embeddings(x: torch.Tensor, name: str, dim: int | None = None) -> torch.Tensor:
    """Require a non-empty (N, D) floating tensor of finite values (and D == ``dim`` when given)."""
    if not isinstance(x, torch.Tensor):
        raise InputError(f"{name} must be a torch.Tensor of shape (N, D), got {type(x).__name__}")
    if x.ndim != 2:
        raise InputError(f"{name} must have shape (N, D), got shape {tuple(x.shape)}; stack the embeddings into rows")
    if not x.is_floating_point():
        raise InputError(f"{name} must be a floating tensor, got dtype {x.dtype}; convert it with .float()")
    if x.shape[0] == 0:
        raise InputError(f"{name} is empty (shape {tuple(x.shape)}); pass at least one embedding")
    if x.shape[1] == 0:
        raise InputError(f"{name} has zero dimensions (shape {tuple(x.shape)})")
    if dim is not None and x.shape[1] != dim:
        raise IncompatibleError(
            f"{name} has dimension {x.shape[1]} but the statistics have dimension {dim}; "
            "fit the statistics on embeddings of the same encoder"
        )
    finite = torch.isfinite(x)
    if not bool(finite.all()):
        bad_rows = (~finite).any(dim=1).nonzero().flatten()
        raise InputError(
            f"{name} contains NaN or inf in {bad_rows.numel()} row(s) (first: row {int(bad_rows[0])}); "
            "check the encoder's inputs and drop or recompute those embeddings"
        )
    return x


def check_vector(v: torch.Tensor, name: str, dim: int) -> torch.Tensor:
    """Require a finite (D,) floating tensor."""
    if not isinstance(v, torch.Tensor) or v.ndim != 1 or not v.is_floating_point():
        shape = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
        raise InputError(f"{name} must be a floating tensor of shape ({dim},), got {shape}")
    if v.shape[0] != dim:
        raise IncompatibleError(f"{name} has dimension {v.shape[0]} but the embeddings have dimension {dim}")
    if not bool(torch.isfinite(v).all()):
        raise InputError(f"{name} contains NaN or inf; recompute it from finite embeddings")
    return v
