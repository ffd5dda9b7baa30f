"""Validation of the gap operations' scalar arguments (the embedding tensors' checks are in
``robomutual.tensor_checks``, which the data layer shares).

Each check raises ``InputError`` naming the argument, the bad value and the fix.
"""

from __future__ import annotations

from robomutual.errors import InputError


def check_alpha(alpha: float) -> float:
    """Cosine lower bound: a real number in [-1, 1]."""
    if not isinstance(alpha, int | float) or isinstance(alpha, bool) or not -1.0 <= float(alpha) <= 1.0:
        raise InputError(f"alpha={alpha!r} must be a cosine similarity in [-1, 1]; the paper's default is 0.2")
    return float(alpha)


def check_std(std: float) -> float:
    """Gaussian noise scale: a finite number >= 0."""
    if not isinstance(std, int | float) or isinstance(std, bool) or not 0.0 <= float(std) < float("inf"):
        raise InputError(f"std={std!r} must be a finite number >= 0 (for example 0.05)")
    return float(std)
