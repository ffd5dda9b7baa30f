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


def _masked_ce(logit, ids):
    """Diagonal targets; the other samples with the same instruction are left out of each row and column."""
    n = len(logit)
    total = 0.0
    for transpose in (False, True):
        for i in range(n):
            row = [logit[j][i] if transpose else logit[i][j] for j in range(n)]
            keep = [j for j in range(n) if j == i or ids[j] != ids[i]]
            total += (-row[i] + math.log(sum(math.exp(row[j]) for j in keep))) / n
    return 0.5 * total


@pytest.mark.parametrize("seed", [0, 1])
def test_same_instruction_masking_matches_loop(seed):
    g = torch.Generator().manual_seed(seed)
    goal, text = torch.randn(6, 5, generator=g, dtype=torch.float64), torch.randn(6, 5, generator=g, dtype=torch.float64)
    ids = [0, 1, 0, 2, 1, 0]
    logit = [[7.0 * _cos(goal[i], text[j]) for j in range(6)] for i in range(6)]
    got = decisionnce_t_loss(goal, text, logit_scale=7.0, text_ids=torch.tensor(ids))
    assert float(got) == pytest.approx(_masked_ce(logit, ids), rel=1e-9)


def test_masking_removes_the_identical_instruction_floor():
    # two samples with the same instruction and perfectly aligned goals: with diagonal labels the columns of the
    # identical text cannot be told apart, so the loss stays near log 2; with the duplicates masked it reaches ~0
    text = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    goal = text.clone()
    diag = float(decisionnce_t_loss(goal, text, logit_scale=100.0))
    multi = float(decisionnce_t_loss(goal, text, logit_scale=100.0, text_ids=torch.tensor([0, 0, 1, 1])))
    assert diag > 0.99 * math.log(2)
    assert multi < 1e-6


def test_learned_logit_scale_gets_a_gradient():
    scale = torch.tensor(14.3, requires_grad=True)
    g = torch.Generator().manual_seed(0)
    loss = decisionnce_t_loss(torch.randn(4, 3, generator=g), torch.randn(4, 3, generator=g), logit_scale=scale)
    loss.backward()
    assert scale.grad is not None and float(scale.grad.abs()) > 0


def test_same_task_masking_matches_loop():
    # paraphrases (ids 0 / 1) of one task (0): with task ids the two are not each other's negatives
    g = torch.Generator().manual_seed(3)
    goal, text = torch.randn(5, 4, generator=g, dtype=torch.float64), torch.randn(5, 4, generator=g, dtype=torch.float64)
    text_ids, task_ids = [0, 1, 2, 0, 3], [0, 0, 1, 0, 2]
    logit = [[3.0 * _cos(goal[i], text[j]) for j in range(5)] for i in range(5)]
    got = decisionnce_t_loss(goal, text, logit_scale=3.0, text_ids=torch.tensor(text_ids),
                             task_ids=torch.tensor(task_ids))
    assert float(got) == pytest.approx(_masked_ce(logit, task_ids), rel=1e-9)
    by_text = decisionnce_t_loss(goal, text, logit_scale=3.0, text_ids=torch.tensor(text_ids))
    assert float(by_text) != pytest.approx(float(got), rel=1e-6)
