"""`robomutual gap fit` / `gap report` end to end on a saved embedding file, figures included."""

from __future__ import annotations

import json

import matplotlib.image as mpimg
import numpy as np
import pytest
import torch

from robomutual.cli import main
from robomutual.data.embeddings import EmbeddingSet
from robomutual.encoders.identity import EncoderIdentity
from robomutual.errors import InputError
from robomutual.gap import GapStats
from tests.conftest import make_gapped_embeddings


def _assert_real_image(path):
    assert path.is_file() and path.stat().st_size > 2000, path
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pixels = mpimg.imread(path)
    assert pixels.ndim == 3 and min(pixels.shape[:2]) > 100
    assert float(np.std(pixels[..., :3])) > 0.01, f"{path} is a blank image"


def test_embedding_file_round_trip(tmp_path, gapped):
    loaded = EmbeddingSet.load(gapped.save(tmp_path / "emb.safetensors"))
    for key in ("visual", "visual_task", "text", "text_task"):
        assert torch.equal(getattr(loaded, key), getattr(gapped, key))
    assert loaded.task_names == gapped.task_names and loaded.instructions == gapped.instructions
    assert loaded.encoder == gapped.encoder and loaded.visual_episode == gapped.visual_episode
    assert loaded.text_is_canonical == gapped.text_is_canonical


def test_gap_fit_then_report(tmp_path, gapped):
    emb = gapped.save(tmp_path / "emb.safetensors")
    fit_dir = tmp_path / "fit"
    assert main(["gap", "fit", f"--embeddings={emb}", f"--output_dir={fit_dir}", "--gap.delete_k=4"]) == 0
    stats = GapStats.load(fit_dir / "gap_stats.safetensors", expected_encoder=gapped.encoder)
    torch.testing.assert_close(stats.visual_mean, gapped.visual.mean(0))
    assert json.loads((fit_dir / "config.json").read_text())["config"]["gap"]["delete_k"] == 4
    _assert_real_image(fit_dir / "mean_difference.png")

    rep_dir = tmp_path / "report"
    args = ["gap", "report", f"--embeddings={emb}", f"--stats={fit_dir / 'gap_stats.safetensors'}",
            f"--output_dir={rep_dir}", "--gap.delete_k=4"]
    assert main(args) == 0
    report = json.loads((rep_dir / "report.json").read_text())
    assert set(report["by_collapse"]) == {"none", "centralize", "delete", "both"}
    centr, raw = report["by_collapse"]["centralize"], report["by_collapse"]["none"]
    assert centr["retrieval"]["visual_to_text"]["top1"] > raw["retrieval"]["visual_to_text"]["top1"]
    assert report["by_collapse"]["delete"]["output_dim"] == gapped.dim - 4
    for name in report["figures"].values():
        _assert_real_image(rep_dir / name)
    assert set(report["figures"]) == {"mean_difference", "heatmap_raw", "heatmap_collapsed", "tsne"}


def test_report_refuses_stats_of_another_encoder(tmp_path, gapped, capsys):
    emb = gapped.save(tmp_path / "emb.safetensors")
    other = make_gapped_embeddings(seed=1)  # same dimension, different encoder checksum
    stats = GapStats.fit(other.visual, other.text, encoder=other.encoder).save(tmp_path / "other.safetensors")
    code = main(["gap", "report", f"--embeddings={emb}", f"--stats={stats}", f"--output_dir={tmp_path / 'r'}"])
    assert code == 1
    assert "recompute the gap statistics" in capsys.readouterr().err


def test_cli_errors_are_clear(tmp_path, capsys):
    assert main(["gap", "fit"]) == 1
    assert "--embeddings is required" in capsys.readouterr().err
    assert main(["gap", "fit", f"--embeddings={tmp_path / 'none.safetensors'}"]) == 1
    assert "robomutual embed" in capsys.readouterr().err
    assert main(["frobnicate"]) == 2
    assert "unknown verb" in capsys.readouterr().err
    assert main([]) == 0


def test_embedding_set_validates_labels():
    with pytest.raises(InputError, match="outside"):
        EmbeddingSet(torch.randn(2, 4), torch.tensor([0, 5]), torch.randn(1, 4), torch.tensor([0]), ["a"], ["do a"],
                     EncoderIdentity("x", 4, "c"))
    with pytest.raises(InputError, match="encoder identity says 8"):
        EmbeddingSet(torch.randn(2, 4), torch.tensor([0, 0]), torch.randn(1, 4), torch.tensor([0]), ["a"], ["do a"],
                     EncoderIdentity("x", 8, "c"))


def test_gap_fit_embeds_a_dataset_in_one_command(tmp_path):
    """`gap fit --dataset --encoder_dir` (the corpus statistics in one command) gives the statistics `embed` then
    `gap fit --embeddings` give; a half-given pair of flags is refused, naming them."""
    from robomutual.encoders import EncoderConfig, MultimodalEncoder
    from tests.conftest import write_square_episodes

    write_square_episodes(tmp_path / "corpus", num_tasks=2, demos=2, length=5, size=32)
    torch.manual_seed(0)
    MultimodalEncoder(EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)).save(tmp_path / "encoder")
    common = ["--threads=1"]
    assert main(["embed", f"--dataset={tmp_path / 'corpus'}", f"--encoder_dir={tmp_path / 'encoder'}",
                 f"--out={tmp_path / 'emb.safetensors'}", f"--output_dir={tmp_path / 'embed'}", *common]) == 0
    assert main(["gap", "fit", f"--embeddings={tmp_path / 'emb.safetensors'}", f"--output_dir={tmp_path / 'two'}",
                 *common]) == 0
    assert main(["gap", "fit", f"--dataset={tmp_path / 'corpus'}", f"--encoder_dir={tmp_path / 'encoder'}",
                 f"--output_dir={tmp_path / 'one'}", *common]) == 0
    encoder = MultimodalEncoder.load(tmp_path / "encoder").identity
    two = GapStats.load(tmp_path / "two" / "gap_stats.safetensors", expected_encoder=encoder)
    one = GapStats.load(tmp_path / "one" / "gap_stats.safetensors", expected_encoder=encoder)
    for name in ("visual_mean", "text_mean"):
        torch.testing.assert_close(getattr(one, name), getattr(two, name), rtol=0, atol=0)
    for bad in ([f"--dataset={tmp_path / 'corpus'}"], [f"--encoder_dir={tmp_path / 'encoder'}"],
                [f"--dataset={tmp_path / 'corpus'}", f"--encoder_dir={tmp_path / 'encoder'}",
                 f"--embeddings={tmp_path / 'emb.safetensors'}"]):
        with pytest.raises(InputError, match="--dataset"):
            from robomutual.gap.cli import GapFitConfig, gap_fit

            gap_fit(GapFitConfig(**{a.split("=")[0][2:]: a.split("=", 1)[1] for a in bad},
                                 output_dir=tmp_path / "bad"))
