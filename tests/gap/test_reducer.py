"""GapReducer: each collapse and corrupt setting against the plain formula, modes, and persistence."""

from __future__ import annotations

import json

import pytest
import torch

from robomutual.encoders.identity import EncoderIdentity
from robomutual.errors import IncompatibleError, InputError
from robomutual.gap import GapConfig, GapReducer, GapStats, l2_normalize


@pytest.fixture
def stats() -> GapStats:
    g = torch.Generator().manual_seed(0)
    return GapStats.fit(torch.randn(50, 16, generator=g) + 1, torch.randn(20, 16, generator=g) - 2,
                        encoder=EncoderIdentity("synthetic", 16, "x"))


def _reference(x, stats, modality, collapse, k):
    mean = stats.visual_mean if modality == "visual" else stats.text_mean
    if collapse in ("centralize", "both"):
        x = x - mean
    if collapse in ("delete", "both"):
        gap = (stats.visual_mean - stats.text_mean).abs()
        drop = set(torch.argsort(gap, descending=True)[:k].tolist())
        x = x[:, [j for j in range(x.shape[1]) if j not in drop]]
    return x / x.norm(dim=1, keepdim=True)


@pytest.mark.parametrize("collapse", ["none", "centralize", "delete", "both"])
@pytest.mark.parametrize("modality", ["visual", "text"])
def test_eval_mode_is_collapse_then_normalise(stats, collapse, modality):
    reducer = GapReducer(GapConfig(collapse=collapse, delete_k=5, corrupt="cosine"), stats).eval()
    x = torch.randn(9, 16)
    out = reducer(x, modality)
    torch.testing.assert_close(out, _reference(x, stats, modality, collapse, 5), atol=1e-6, rtol=0)
    assert out.shape[1] == reducer.output_dim == (11 if collapse in ("delete", "both") else 16)
    assert torch.equal(out, reducer(x, modality))  # no noise at evaluation


def test_training_mode_corrupts_within_alpha(stats):
    reducer = GapReducer(GapConfig(collapse="centralize", corrupt="cosine", alpha=0.6), stats)
    x = torch.randn(500, 16)
    clean = reducer.eval()(x, "visual")
    noisy = reducer.train()(x, "visual", generator=torch.Generator().manual_seed(0))
    cos = (clean * noisy).sum(1)
    torch.testing.assert_close(noisy.norm(dim=1), torch.ones(500), atol=1e-5, rtol=0)
    assert cos.min() >= 0.6 - 1e-5 and cos.max() <= 1 + 1e-5 and cos.std() > 0.05


def test_gaussian_and_no_corruption(stats):
    x = torch.randn(40, 16)
    none = GapReducer(GapConfig(corrupt="none"), stats).train()
    assert torch.equal(none(x, "text"), none.eval()(x, "text"))
    gauss = GapReducer(GapConfig(corrupt="gaussian", gaussian_std=0.2), stats).train()
    noisy = gauss(x, "text", generator=torch.Generator().manual_seed(1))
    clean = gauss.eval()(x, "text")
    assert not torch.allclose(noisy, clean)
    torch.testing.assert_close(noisy.norm(dim=1), torch.ones(40), atol=1e-5, rtol=0)


def test_save_load_round_trip_and_state_dict(stats, tmp_path):
    reducer = GapReducer(GapConfig(collapse="both", delete_k=3, corrupt="gaussian", gaussian_std=0.05), stats)
    reducer.save(tmp_path / "gap")
    loaded = GapReducer.load(tmp_path / "gap", expected_encoder=stats.encoder)
    assert loaded.config == reducer.config
    x = torch.randn(4, 16)
    assert torch.equal(loaded.eval()(x, "visual"), reducer.eval()(x, "visual"))
    assert {"visual_mean", "text_mean", "keep_mask"} <= set(reducer.state_dict())
    with pytest.raises(IncompatibleError):
        GapReducer.load(tmp_path / "gap", expected_encoder=EncoderIdentity("synthetic", 16, "other"))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"collapse": "squash"}, "collapse='squash'"),
        ({"corrupt": "salt"}, "corrupt='salt'"),
        ({"alpha": 2.0}, "alpha=2.0"),
        ({"gaussian_std": -1.0}, "std=-1.0"),
        ({"collapse": "delete", "delete_k": 0}, "delete_k=0"),
        ({"collapse": "delete", "delete_fraction": 1.0}, "delete_fraction=1.0"),
    ],
)
def test_config_rejects_bad_values(kwargs, match):
    with pytest.raises(InputError, match=match):
        GapConfig(**kwargs)


def test_reducer_rejects_k_too_large_wrong_dim_and_modality(stats):
    with pytest.raises(InputError, match=r"k=16 must be an integer in \[0, 16\)"):
        GapReducer(GapConfig(collapse="delete", delete_k=16), stats)
    reducer = GapReducer(GapConfig(), stats)
    with pytest.raises(IncompatibleError, match="dimension 8"):
        reducer(torch.randn(2, 8), "visual")
    with pytest.raises(InputError, match="modality='audio'"):
        reducer(torch.randn(2, 16), "audio")


def test_centralize_aligns_matched_pairs_of_a_gapped_space(gapped):
    stats = GapStats.fit(gapped.visual, gapped.text)
    reducer = GapReducer(GapConfig(collapse="centralize"), stats).eval()
    raw = l2_normalize(gapped.visual) @ l2_normalize(gapped.text).T
    col = reducer(gapped.visual, "visual") @ reducer(gapped.text, "text").T
    same = gapped.visual_task[:, None] == gapped.text_task[None, :]
    # after centralize, matched pairs are far more similar than unmatched ones; before, the offset hides it
    assert (col[same].mean() - col[~same].mean()) > 3 * (raw[same].mean() - raw[~same].mean())


def test_delete_removes_a_fraction_of_the_dimension_unless_k_is_given(stats, tmp_path):
    dims = torch.Generator().manual_seed(1)
    big = GapStats.fit(torch.randn(40, 384, generator=dims), torch.randn(40, 384, generator=dims) + 0.5,
                       encoder=EncoderIdentity("synthetic", 384, "x"))
    default = GapReducer(GapConfig(collapse="delete"), big)
    assert default.delete_k == round(384 * 80 / 1024) == 30 and default.output_dim == 384 - 30
    x = torch.randn(3, 384, generator=dims)
    torch.testing.assert_close(default.eval()(x, "text"), _reference(x, big, "text", "delete", 30))
    assert GapReducer(GapConfig(collapse="delete", delete_fraction=0.25), big).output_dim == 384 - 96
    assert GapReducer(GapConfig(collapse="both", delete_k=7), big).output_dim == 384 - 7  # k wins
    assert GapReducer(GapConfig(collapse="centralize"), big).delete_k == 0
    assert GapReducer(GapConfig(collapse="delete", delete_fraction=0.01), stats).delete_k == 1  # at least one
    # a reducer saved before the fraction existed (delete_k = 80 in its config) keeps its k
    old = GapReducer(GapConfig(collapse="delete", delete_k=80), big).save(tmp_path / "old")
    config = json.loads((old / "gap_config.json").read_text())
    del config["delete_fraction"]
    (old / "gap_config.json").write_text(json.dumps(config))
    assert GapReducer.load(old).delete_k == 80
