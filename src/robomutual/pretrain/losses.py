"""DecisionNCE objectives (Li et al., 2024), as used to pretrain the Robo-MUTUAL encoder.

Both take raw embeddings and normalise them here. The cross-entropy is symmetric over rows (visual -> text)
and columns (text -> visual). Targets are the diagonal (sample i's clip matches sample i's instruction), as in
DecisionNCE. With few tasks per batch, diagonal-only labels make the other samples of the same instruction
negatives, and for k identical texts the text -> visual term cannot fall below log(k). Given ``text_ids``
(one id per distinct instruction string), those same-instruction entries are masked out of every row and
column, so a sample is contrasted only with samples of other instructions and the floor is gone. Given
``task_ids`` as well, the other samples of the same TASK are masked too: two paraphrases of one task are then not
each other's negatives (with string ids alone they are, and the loss pushes a task's own clips apart).

``logit_scale`` may be a float (DecisionNCE's fixed 100) or a tensor (a learned temperature, CLIP-style).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _mask_same(logits: torch.Tensor, *id_rows: torch.Tensor | None) -> torch.Tensor:
    """Remove, from every row and column, the other samples that share an id with it in any of ``id_rows``."""
    n = logits.shape[0]
    same = torch.zeros(n, n, dtype=torch.bool, device=logits.device)
    for ids in id_rows:
        if ids is None:
            continue
        if ids.shape != (n,):
            raise ValueError(f"ids must have shape ({n},), got {tuple(ids.shape)}")
        same |= ids[:, None] == ids[None, :]
    others = same & ~torch.eye(n, dtype=torch.bool, device=logits.device)
    return logits.masked_fill(others, float("-inf")) if bool(others.any()) else logits


def _symmetric_ce(logits: torch.Tensor, text_ids: torch.Tensor | None = None,
                  task_ids: torch.Tensor | None = None) -> torch.Tensor:
    logits = _mask_same(logits, text_ids, task_ids)
    labels = torch.arange(logits.shape[0], device=logits.device)
    return 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.T, labels))


def _check(*tensors: torch.Tensor) -> None:
    shapes = {tuple(t.shape) for t in tensors}
    if len(shapes) != 1 or tensors[0].ndim != 2 or tensors[0].shape[0] < 1:
        raise ValueError(f"embeddings must all be (B, D) with the same shape, got {[tuple(t.shape) for t in tensors]}")


def decisionnce_t_loss(visual_goal: torch.Tensor, text: torch.Tensor, logit_scale: float | torch.Tensor = 100.0,
                       text_ids: torch.Tensor | None = None, task_ids: torch.Tensor | None = None) -> torch.Tensor:
    """InfoNCE between normalised ``phi(last) - phi(first)`` and normalised ``phi_L(instruction)`` (DecisionNCE-T)."""
    _check(visual_goal, text)
    logits = logit_scale * F.normalize(visual_goal, dim=-1) @ F.normalize(text, dim=-1).T
    return _symmetric_ce(logits, text_ids, task_ids)


def decisionnce_p_loss(first: torch.Tensor, last: torch.Tensor, text: torch.Tensor,
                       logit_scale: float | torch.Tensor = 100.0, text_ids: torch.Tensor | None = None,
                       task_ids: torch.Tensor | None = None) -> torch.Tensor:
    """Logits ``scale * (cos(phi(last), phi_L) - cos(phi(first), phi_L))`` (DecisionNCE-P)."""
    _check(first, last, text)
    t = F.normalize(text, dim=-1)
    logits = logit_scale * (F.normalize(last, dim=-1) @ t.T - F.normalize(first, dim=-1) @ t.T)
    return _symmetric_ce(logits, text_ids, task_ids)
