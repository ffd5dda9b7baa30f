"""DecisionNCE losses against a plain loop over the batch."""

from __future__ import annotations

import math

import pytest
import torch

from robomutual.pretrain import decisionnce_p_loss, decisionnce_t_loss


def _cos(a, b):
    return float(a @ b) / (float(a.norm()) * float(b.norm()))


def _symmetric_ce(logit):
    n = len(logit)
    rows = [-logit[i][i] + math.log(sum(math.exp(logit[i][j]) for j in range(n))) for i in range(n)]
    cols = [-logit[j][j] + math.log(sum(math.exp(logit[i][j]) for i in range(n))) for j in range(n)]
    return 0.5 * (sum(rows) / n + sum(cols) / n)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_t_loss_matches_loop(seed):
    g = torch.Generator().manual_seed(seed)
    goal, text = torch.randn(5, 7, generator=g, dtype=torch.float64), torch.randn(5, 7, generator=g, dtype=torch.float64)
    logit = [[10.0 * _cos(goal[i], text[j]) for j in range(5)] for i in range(5)]
    assert float(decisionnce_t_loss(goal, text, logit_scale=10.0)) == pytest.approx(_symmetric_ce(logit), rel=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_p_loss_matches_loop(seed):
    g = torch.Generator().manual_seed(seed)
    first, last, text = (torch.randn(4, 6, generator=g, dtype=torch.float64) for _ in range(3))
    logit = [[5.0 * (_cos(last[i], text[j]) - _cos(first[i], text[j])) for j in range(4)] for i in range(4)]
    assert float(decisionnce_p_loss(first, last, text, logit_scale=5.0)) == pytest.approx(_symmetric_ce(logit), rel=1e-9)


def test_losses_reward_alignment_and_check_shapes():
    text = torch.eye(4)
    assert decisionnce_t_loss(text * 3, text) < decisionnce_t_loss(text.roll(1, 0), text)
    with pytest.raises(ValueError, match="same shape"):
        decisionnce_t_loss(torch.randn(3, 4), torch.randn(2, 4))
