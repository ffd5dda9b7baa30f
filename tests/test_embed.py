"""`robomutual embed`: visual goals of every demo and every instruction, checked against direct computation."""

from __future__ import annotations

import h5py
import torch

from robomutual.cli import main
from robomutual.data.embeddings import EmbeddingSet
from robomutual.embed import embed_dataset
from robomutual.encoders import EncoderConfig, MultimodalEncoder
from robomutual.envs.demos import make_jobs, run_jobs
from robomutual.envs.tasks import get_task
from tests.conftest import write_square_episodes


def test_embed_matches_direct_encoding_and_adds_paraphrases(tmp_path):
    write_square_episodes(tmp_path / "d", num_tasks=2, demos=3)
    run_jobs(make_jobs("ambiguous", tmp_path / "d", 1, 0, 32, None, 2.0, tasks=["drawer-open"]), 1, False)
    torch.manual_seed(0)
    encoder = MultimodalEncoder(EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)).eval()
    emb = embed_dataset(encoder, tmp_path / "d", batch_size=2)
    assert emb.task_names == ["drawer-open", "slide-left", "slide-right"]
    assert emb.visual.shape == (7, 384) and emb.encoder == encoder.identity
    with h5py.File(tmp_path / "d" / "slide-right_demo.hdf5", "r") as f:
        frames = torch.from_numpy(f["data/demo_2/obs/agentview_rgb"][:])
    row = emb.visual_episode.index("slide-right_demo.hdf5:demo_2")
    expected = encoder.encode_visual_goal(frames[:1], frames[-1:])[0]
    torch.testing.assert_close(emb.visual[row], expected, atol=1e-5, rtol=1e-5)
    drawer = get_task("ambiguous", "drawer-open")
    drawer_texts = [t for t, k in zip(emb.instructions, emb.text_task.tolist(), strict=True) if k == 0]
    # the training paraphrases only: the held-out evaluation paraphrases never reach the cache
    assert drawer_texts == [drawer.instruction, *drawer.train_paraphrases]
    assert not set(drawer.eval_paraphrases) & set(emb.instructions)
    assert [t for t, k in zip(emb.instructions, emb.text_task.tolist(), strict=True) if k == 1] == ["move the square to the left"]
    assert sum(emb.text_is_canonical) == 3


def test_embed_cli_then_gap_report(tmp_path):
    write_square_episodes(tmp_path / "d", num_tasks=4, demos=3)
    out = tmp_path / "emb.safetensors"
    assert main(["embed", f"--dataset={tmp_path / 'd'}", f"--out={out}", f"--output_dir={tmp_path / 'run'}",
                 "--encoder.visual=small-cnn", "--encoder.image_size=32", "--threads=1",
                 f"--save_encoder={tmp_path / 'enc'}"]) == 0
    emb = EmbeddingSet.load(out)
    assert emb.visual.shape[0] == 12
    assert MultimodalEncoder.load(tmp_path / "enc").identity == emb.encoder  # the encoder that embedded them
    assert main(["gap", "report", f"--embeddings={out}", f"--output_dir={tmp_path / 'rep'}", "--gap.delete_k=10",
                 "--tsne=false"]) == 0
    assert (tmp_path / "rep" / "report.json").is_file()


def test_training_refuses_embeddings_of_another_dataset_with_the_same_file_names(tmp_path):
    import shutil

    import pytest

    from robomutual.errors import IncompatibleError
    from robomutual.policy.data import ChunkDataset

    write_square_episodes(tmp_path / "a", num_tasks=2, demos=2, seed=0)
    write_square_episodes(tmp_path / "b", num_tasks=2, demos=2, seed=1)  # same file and demo names, other squares
    torch.manual_seed(0)
    encoder = MultimodalEncoder(EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)).eval()
    emb_a = EmbeddingSet.load(embed_dataset(encoder, tmp_path / "a").save(tmp_path / "a.safetensors"))
    assert len(emb_a.visual_fingerprint) == 4 and len(set(emb_a.visual_fingerprint)) == 4  # saved, one per demo
    assert ChunkDataset.load(tmp_path / "a", emb_a, chunk=2, image_size=32).agent.shape[0] == 4 * 8
    with pytest.raises(IncompatibleError, match=r"demo slide-left_demo.hdf5:demo_0 .*robomutual embed --dataset="):
        ChunkDataset.load(tmp_path / "b", emb_a, chunk=2, image_size=32)
    # frames identical, one action changed: still another demo
    shutil.copytree(tmp_path / "a", tmp_path / "c")
    with h5py.File(tmp_path / "c" / "slide-right_demo.hdf5", "r+") as f:
        f["data/demo_1/actions"][3, 0] += 0.5
    with pytest.raises(IncompatibleError, match=r"demo slide-right_demo.hdf5:demo_1 "):
        ChunkDataset.load(tmp_path / "c", emb_a, chunk=2, image_size=32)
    # a file written before fingerprints were recorded is refused, with the command that fixes it
    emb_a.visual_fingerprint = []
    old = EmbeddingSet.load(emb_a.save(tmp_path / "old.safetensors"))
    with pytest.raises(IncompatibleError, match=r"no demo fingerprints.*robomutual embed --dataset="):
        ChunkDataset.load(tmp_path / "a", old, chunk=2, image_size=32)
