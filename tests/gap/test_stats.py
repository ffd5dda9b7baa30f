"""GapStats: fitting, streaming, persistence and the errors on bad input."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.torch import save_file

from robomutual.encoders.identity import EncoderIdentity
from robomutual.errors import IncompatibleError, InputError
from robomutual.gap import GapStats, GapStatsAccumulator

ENC = EncoderIdentity("minilm+resnet18", 8, "abc123")


def test_fit_gives_the_means_and_counts():
    visual, text = torch.randn(30, 8), torch.randn(7, 8) + 2
    stats = GapStats.fit(visual, text, encoder=ENC)
    torch.testing.assert_close(stats.visual_mean, visual.mean(0))
    torch.testing.assert_close(stats.text_mean, text.mean(0))
    assert (stats.count_visual, stats.count_text, stats.dim, stats.encoder) == (30, 7, 8, ENC)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 40), m=st.integers(1, 40), data=st.data())
def test_streaming_equals_in_memory_fit(n, m, data):
    g = torch.Generator().manual_seed(data.draw(st.integers(0, 1000)))
    visual, text = torch.randn(n, 6, generator=g) * 3, torch.randn(m, 6, generator=g) - 1
    cuts_v = sorted(data.draw(st.lists(st.integers(1, n), max_size=4))) if n > 1 else []
    cuts_t = sorted(data.draw(st.lists(st.integers(1, m), max_size=4))) if m > 1 else []
    acc = GapStatsAccumulator(dim=6)
    for lo, hi in zip([0, *cuts_v], [*cuts_v, n], strict=True):
        if hi > lo:
            acc.update_visual(visual[lo:hi])
    for lo, hi in zip([0, *cuts_t], [*cuts_t, m], strict=True):
        if hi > lo:
            acc.update_text(text[lo:hi])
    streamed, whole = acc.finalize(), GapStats.fit(visual, text)
    torch.testing.assert_close(streamed.visual_mean, whole.visual_mean, atol=1e-6, rtol=0)
    torch.testing.assert_close(streamed.text_mean, whole.text_mean, atol=1e-6, rtol=0)
    assert (streamed.count_visual, streamed.count_text) == (n, m)


def test_save_load_is_bit_exact(tmp_path):
    stats = GapStats.fit(torch.randn(11, 8), torch.randn(5, 8), encoder=ENC)
    path = stats.save(tmp_path / "sub" / "gap_stats.safetensors")
    loaded = GapStats.load(path, expected_encoder=ENC)
    assert torch.equal(loaded.visual_mean, stats.visual_mean) and torch.equal(loaded.text_mean, stats.text_mean)
    assert loaded.visual_mean.dtype == stats.visual_mean.dtype
    assert (loaded.count_visual, loaded.count_text, loaded.encoder) == (11, 5, ENC)
    assert not list(tmp_path.glob("**/*.tmp"))


def test_load_refuses_statistics_of_another_encoder(tmp_path):
    path = GapStats.fit(torch.randn(3, 8), torch.randn(3, 8), encoder=ENC).save(tmp_path / "s.safetensors")
    other = EncoderIdentity("minilm+resnet18", 8, "different")
    with pytest.raises(IncompatibleError, match="different"):
        GapStats.load(path, expected_encoder=other)


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="robomutual gap fit"):
        GapStats.load(tmp_path / "missing.safetensors")
    foreign = tmp_path / "foreign.safetensors"
    save_file({"visual_mean": torch.zeros(3), "text_mean": torch.zeros(3)}, str(foreign))
    with pytest.raises(InputError, match="not a gap statistics file written by robomutual"):
        GapStats.load(foreign)
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not a safetensors file")
    with pytest.raises(InputError, match="not a readable safetensors file"):
        GapStats.load(garbage)


def test_stats_without_identity_cannot_be_checked(tmp_path):
    path = GapStats.fit(torch.randn(3, 8), torch.randn(3, 8)).save(tmp_path / "s.safetensors")
    with pytest.raises(IncompatibleError, match="records no encoder identity"):
        GapStats.load(path, expected_encoder=ENC)


def test_bad_inputs_raise_with_the_value():
    with pytest.raises(IncompatibleError, match="dimension 5 but the statistics have dimension 8"):
        GapStats.fit(torch.randn(3, 8), torch.randn(3, 5))
    with pytest.raises(InputError, match="empty"):
        GapStats.fit(torch.randn(0, 8), torch.randn(3, 8))
    with pytest.raises(InputError, match="NaN or inf"):
        GapStats.fit(torch.randn(3, 8), torch.full((2, 8), float("nan")))
    with pytest.raises(InputError, match="no text embeddings"):
        acc = GapStatsAccumulator(dim=8)
        acc.update_visual(torch.randn(2, 8))
        acc.finalize()
    stats = GapStats.fit(torch.randn(3, 8), torch.randn(3, 8))
    for k in (8, 9, -1):
        with pytest.raises(InputError, match=rf"k={k} must be an integer in \[0, 8\)"):
            stats.top_gap_dims(k)
    with pytest.raises(IncompatibleError, match="dimension 8 but the embeddings have dimension 4"):
        stats.check_compatible(4)


def test_top_gap_dims_orders_largest_first():
    stats = GapStats(torch.tensor([0.0, 5.0, -1.0, 0.5]), torch.tensor([0.0, 0.0, 2.0, 0.0]), 1, 1)
    assert stats.top_gap_dims(3).tolist() == [1, 2, 3]
    assert stats.top_gap_dims(0).tolist() == []
