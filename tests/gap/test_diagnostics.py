"""Retrieval and cosine statistics against straightforward loop implementations."""

from __future__ import annotations

import pytest
import torch

from robomutual.errors import InputError
from robomutual.gap import GapStats, centralize, matched_cosine_stats, modality_gap_norm, retrieval_accuracy


def _loop_retrieval(queries, qlab, keys, klab, k):
    """Independent reference: prototype per class by a Python loop, then rank by sorting."""
    classes = sorted(set(klab.tolist()))
    protos = []
    for c in classes:
        rows = [keys[i] / keys[i].norm() for i in range(len(klab)) if int(klab[i]) == c]
        mean = torch.stack(rows).double().mean(0)
        protos.append(mean / mean.norm())
    hits = 0
    for i in range(len(qlab)):
        q = queries[i].double() / queries[i].double().norm()
        scores = [float(q @ p) for p in protos]
        true = scores[classes.index(int(qlab[i]))]
        hits += sum(s > true for s in scores) < k
    return hits / len(qlab)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_class_retrieval_matches_loop_reference(seed):
    g = torch.Generator().manual_seed(seed)
    visual, text = torch.randn(40, 12, generator=g), torch.randn(21, 12, generator=g)
    vlab, tlab = torch.randint(0, 7, (40,), generator=g), torch.arange(7).repeat(3)
    result = retrieval_accuracy(visual, text, vlab, tlab, ks=(1, 3))
    for k in (1, 3):
        assert result["visual_to_text"][f"top{k}"] == pytest.approx(_loop_retrieval(visual, vlab, text, tlab, k))
        present = torch.isin(tlab, vlab)
        ref = _loop_retrieval(text[present], tlab[present], visual, vlab, k)
        if bool(present.all()):
            assert result["text_to_visual"][f"top{k}"] == pytest.approx(ref)
    assert result["visual_to_text"]["num_classes"] == 7


def test_matched_pairs_identical_embeddings_retrieve_perfectly():
    x = torch.randn(10, 16)
    result = retrieval_accuracy(x, x.clone())
    assert result["visual_to_text"]["top1"] == 1.0 and result["text_to_visual"]["top1"] == 1.0
    shuffled = retrieval_accuracy(x, x.roll(1, dims=0))
    assert shuffled["visual_to_text"]["top1"] < 0.5


def test_centralize_raises_retrieval_on_a_gapped_space(gapped):
    stats = GapStats.fit(gapped.visual, gapped.text)
    raw = retrieval_accuracy(gapped.visual, gapped.text, gapped.visual_task, gapped.text_task)
    col = retrieval_accuracy(centralize(gapped.visual, stats.visual_mean), centralize(gapped.text, stats.text_mean),
                             gapped.visual_task, gapped.text_task)
    assert col["visual_to_text"]["top1"] >= 0.9
    assert col["visual_to_text"]["top1"] > raw["visual_to_text"]["top1"]
    assert modality_gap_norm(centralize(gapped.visual, stats.visual_mean), centralize(gapped.text, stats.text_mean)) \
        < modality_gap_norm(gapped.visual, gapped.text)


def test_matched_cosine_stats_match_loop():
    g = torch.Generator().manual_seed(0)
    visual, text = torch.randn(12, 8, generator=g), torch.randn(4, 8, generator=g)
    vlab, tlab = torch.arange(4).repeat(3), torch.arange(4)
    out = matched_cosine_stats(visual, text, vlab, tlab)
    cos = torch.nn.functional.cosine_similarity(visual.double()[:, None], text.double()[None], dim=-1)
    matched = torch.stack([cos[i, vlab[i]] for i in range(12)])
    unmatched = torch.stack([cos[i, j] for i in range(12) for j in range(4) if j != int(vlab[i])])
    assert out["matched_mean"] == pytest.approx(float(matched.mean()))
    assert out["matched_min"] == pytest.approx(float(matched.min()))
    assert out["margin"] == pytest.approx(float(matched.mean() - unmatched.mean()))


def test_diagnostics_reject_bad_inputs():
    with pytest.raises(InputError, match="matched pairs need as many"):
        retrieval_accuracy(torch.randn(3, 4), torch.randn(4, 4))
    with pytest.raises(InputError, match="have no key of the other modality"):
        retrieval_accuracy(torch.randn(3, 4), torch.randn(2, 4), torch.tensor([0, 1, 2]), torch.tensor([0, 1]))
    with pytest.raises(InputError, match="visual_labels has 2 entries"):
        retrieval_accuracy(torch.randn(3, 4), torch.randn(3, 4), torch.tensor([0, 1]), torch.tensor([0, 1, 2]))


def test_within_group_retrieval_only_competes_inside_the_group():
    from robomutual.gap.diagnostics import within_group_retrieval

    # classes 0/1 form group 0, classes 2/3 group 1; query of class 0 is closest to class 2 overall, but 2 is
    # in another group, so within its group it must pick 0 (closer than 1)
    keys = torch.tensor([[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    queries = torch.tensor([[1.0, 0.0, 0.0], [0.1, 1.0, 0.0], [0.0, 0.1, 1.0]], dtype=torch.float64)
    out = within_group_retrieval(queries, torch.tensor([0, 1, 2]), keys, torch.tensor([0, 1, 2, 3]),
                                 {0: 0, 1: 0, 2: 1, 3: 1})
    # query 2 (class 2) is closer to class 3 inside its group: wrong; the other two right
    assert out["top1"] == pytest.approx(2 / 3)
    assert out["chance_top1"] == pytest.approx(0.5)
    with pytest.raises(InputError, match="no group"):
        within_group_retrieval(queries, torch.tensor([0, 1, 2]), keys, torch.tensor([0, 1, 2, 3]), {0: 0, 1: 0})
