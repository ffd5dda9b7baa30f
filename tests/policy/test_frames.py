"""Frames on disk read back exactly as the in-memory arrays, for every kind of index; a disk-stored run trains the
same policy as an in-memory one."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.errors import InputError
from robomutual.policy.data import ChunkDataset
from robomutual.policy.frames import DiskFrames, DiskFramesWriter


def test_disk_frames_index_like_an_array(tmp_path):
    rng = np.random.default_rng(0)
    parts = [rng.integers(0, 256, (n, 5, 4, 3), dtype=np.uint8) for n in (3, 1, 6)]
    writer = DiskFramesWriter(tmp_path / "frames.u8")
    for part in parts:
        writer.append(part)
    disk, array = writer.close(), np.concatenate(parts)
    assert disk.shape == array.shape and len(disk) == 10 and disk.nbytes == array.nbytes
    mask = rng.random(10) < 0.5
    for index in (slice(2, 9), slice(None, None, 3), [9, 0, 4, 4], np.array([7, 8, 9, 1]), mask, -1, 3, [-2]):
        np.testing.assert_array_equal(disk[index], array[index])
    again = pickle.loads(pickle.dumps(disk))  # into a worker: reopens its own file descriptor
    np.testing.assert_array_equal(again[[5, 6]], array[[5, 6]])
    with pytest.raises(IndexError):
        disk[[10]]
    mixed = DiskFramesWriter(tmp_path / "mixed.u8")
    mixed.append(np.zeros((1, 5, 4, 3), np.uint8))
    with pytest.raises(InputError, match="of shape"):
        mixed.append(np.zeros((1, 5, 5, 3), np.uint8))
    with pytest.raises(InputError, match="not 11 frames"):  # a file cut short (or another run's) is refused
        DiskFrames(tmp_path / "frames.u8", (5, 4, 3), 11)


def test_a_disk_store_gives_the_in_memory_batches(tiny_data, tmp_path):
    emb = EmbeddingSet.load(tiny_data["embeddings"])
    memory = ChunkDataset.load(tiny_data["episodes"], emb, 4, 32)
    disk = ChunkDataset.load(tiny_data["episodes"], emb, 4, 32, frame_store="disk", store_dir=tmp_path / "store")
    assert isinstance(disk.agent, DiskFrames) and isinstance(disk.wrist, DiskFrames)
    rows = torch.tensor([0, 5, 5, 17, 46, 3])
    a, b = memory.batch(rows, "visual"), disk.batch(rows, "visual")
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    with pytest.raises(InputError, match="store_dir"):
        ChunkDataset.load(tiny_data["episodes"], emb, 4, 32, frame_store="disk")


def test_training_from_a_disk_store_matches_memory_and_cleans_up(tiny_data, tmp_path):
    from safetensors.torch import load_file

    from robomutual.policy.train import TrainConfig, train
    from tests.conftest import tiny_policy_config

    def run(store: str):
        return train(TrainConfig(dataset=str(tiny_data["episodes"]), embeddings=str(tiny_data["embeddings"]),
                                 encoder_dir=str(tiny_data["encoder"]), policy=tiny_policy_config(), steps=3,
                                 batch_size=8, warmup_steps=1, frame_store=store, output_dir=tmp_path / store,
                                 progress=False, threads=1))

    memory, disk = run("memory"), run("disk")
    a = load_file(str(memory / "checkpoints" / "last" / "model.safetensors"))
    b = load_file(str(disk / "checkpoints" / "last" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not list(disk.glob("frame_store_*"))
