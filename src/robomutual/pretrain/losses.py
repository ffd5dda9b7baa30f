"""DecisionNCE objectives (Li et al., 2024), as used to pretrain the Robo-MUTUAL encoder.

Both take raw embeddings and normalise them here; labels are the diagonal (sample i's clip matches sample
i's instruction) and the cross-entropy is symmetric over rows (visual -> text) and columns (text -> visual).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _symmetric_ce(logits: torch.Tensor) -> torch.Tensor:
    labels = torch.arange(logits.shape[0], device=logits.device)
    return 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.T, labels))


def _check(*tensors: torch.Tensor) -> None:
    shapes = {tuple(t.shape) for t in tensors}
    if len(shapes) != 1 or tensors[0].ndim != 2 or tensors[0].shape[0] < 1:
        raise ValueError(f"embeddings must all be (B, D) with the same shape, got {[tuple(t.shape) for t in tensors]}")


def decisionnce_t_loss(visual_goal: torch.Tensor, text: torch.Tensor, logit_scale: float = 100.0) -> torch.Tensor:
    """InfoNCE between normalised ``phi(last) - phi(first)`` and normalised ``phi_L(instruction)`` (DecisionNCE-T)."""
    _check(visual_goal, text)
    logits = logit_scale * F.normalize(visual_goal, dim=-1) @ F.normalize(text, dim=-1).T
    return _symmetric_ce(logits)


def decisionnce_p_loss(first: torch.Tensor, last: torch.Tensor, text: torch.Tensor,
                       logit_scale: float = 100.0) -> torch.Tensor:
    """Logits ``scale * (cos(phi(last), phi_L) - cos(phi(first), phi_L))`` (DecisionNCE-P)."""
    _check(first, last, text)
    t = F.normalize(text, dim=-1)
    logits = logit_scale * (F.normalize(last, dim=-1) @ t.T - F.normalize(first, dim=-1) @ t.T)
    return _symmetric_ce(logits)
