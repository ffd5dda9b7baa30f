"""Frame-pair sampling: distinct sorted frames, crops in bounds, determinism, preload equals lazy reads."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from robomutual.data.episodes import index_episodes
from robomutual.errors import InputError
from robomutual.pretrain.pairs import FramePairDataset, StepBatchSampler, crop_box, sample_pair_indices
from tests.conftest import write_square_episodes


@given(length=st.integers(2, 500), seed=st.integers(0, 2**32 - 1))
def test_pair_indices_are_distinct_sorted_and_in_range(length, seed):
    i, j = sample_pair_indices(length, np.random.default_rng(seed))
    assert 0 <= i < j < length


def test_pair_indices_are_uniform():
    rng = np.random.default_rng(0)
    counts = np.zeros(5)
    for _ in range(5000):
        i, j = sample_pair_indices(5, rng)
        counts[i] += 1
        counts[j] += 1
    assert np.allclose(counts / counts.sum(), 0.2, atol=0.02)
    with pytest.raises(InputError, match="at least 2 frames"):
        sample_pair_indices(1, rng)


@given(h=st.integers(8, 200), w=st.integers(8, 200), seed=st.integers(0, 1000))
def test_crop_box_stays_inside(h, w, seed):
    top, left, ch, cw = crop_box(h, w, (0.2, 1.0), np.random.default_rng(seed))
    assert 0 <= top and 0 <= left and top + ch <= h and left + cw <= w and ch > 0 and cw > 0


def test_samples_reproduce_and_preload_matches_lazy(tmp_path):
    write_square_episodes(tmp_path, num_tasks=2, demos=2)
    refs = index_episodes(tmp_path)
    lazy = FramePairDataset([refs], None, 24, seed=3)
    eager = FramePairDataset([refs], None, 24, seed=3, preload=True)
    for k in (0, 5, 17):
        a, b = lazy[k], eager[k]
        assert torch.equal(a["frames"], b["frames"]) and a["text"] == b["text"]
        assert a["frames"].shape == (2, 3, 24, 24)
    assert not torch.equal(lazy[0]["frames"], lazy[1]["frames"])


def test_step_sampler_splits_the_global_batch_across_ranks():
    ranks = [list(StepBatchSampler(2, 4, 8, r, 2)) for r in range(2)]
    assert ranks[0] == [list(range(16, 20)), list(range(24, 28))]
    assert ranks[1] == [list(range(20, 24)), list(range(28, 32))]
    with pytest.raises(InputError, match="divisible"):
        StepBatchSampler(0, 1, 7, 0, 2)


def test_pairs_from_a_lerobot_folder_mixed_with_hdf5(tmp_path):
    from tests.data.layouts import episode_arrays, write_lerobot_v3

    write_square_episodes(tmp_path / "hdf5", num_tasks=1, demos=2)
    write_lerobot_v3(tmp_path / "lerobot", [("stack the cups", episode_arrays(6, 32, seed=0))])
    sources = [index_episodes(tmp_path / "hdf5"), index_episodes(tmp_path / "lerobot")]
    lazy = FramePairDataset(sources, [1.0, 1.0], 24, seed=0)
    eager = FramePairDataset(sources, [1.0, 1.0], 24, seed=0, preload=True)
    texts = set()
    for k in range(12):
        a, b = lazy[k], eager[k]
        assert torch.equal(a["frames"], b["frames"]) and a["text"] == b["text"]
        texts.add(a["text"])
    assert "stack the cups" in texts and len(texts) == 2


def test_endpoint_pairs_are_first_and_last_frames(tmp_path):
    import torchvision.transforms.v2.functional as TF

    from robomutual.data.episodes import FrameReader

    write_square_episodes(tmp_path, num_tasks=2, demos=2, length=7)
    refs = index_episodes(tmp_path)
    reader = FrameReader()
    ends = {(r.path, r.demo): reader.read(r, [0, r.length - 1]) for r in refs}
    always = FramePairDataset([refs], None, 24, seed=1, augment=False, endpoint_prob=1.0)
    for k in range(8):
        got = always[k]["frames"]
        expected = [TF.resize(torch.from_numpy(e).permute(0, 3, 1, 2), [24, 24], antialias=True).float() / 255.0
                    for e in ends.values()]
        assert any(torch.equal(got, e) for e in expected)
    # at 0.5, both kinds of pair occur
    half = FramePairDataset([refs], None, 24, seed=1, augment=False, endpoint_prob=0.5)
    kinds = {any(torch.equal(half[k]["frames"], e) for e in expected) for k in range(40)}
    assert kinds == {True, False}
    with pytest.raises(InputError, match="endpoint_prob"):
        FramePairDataset([refs], None, 24, endpoint_prob=1.5)


def test_sibling_pairs_hold_a_task_and_its_scene_sibling(tmp_path):
    write_square_episodes(tmp_path, num_tasks=4, demos=3)
    refs = index_episodes(tmp_path)
    # left / right share a scene, up / down another; a scene of one task opens no pair
    scenes = {"slide-left": "horizontal", "slide-right": "horizontal", "slide-up": "vertical", "slide-down": "vertical"}
    pairs = FramePairDataset([refs], None, 24, seed=2, sibling_share=1.0, scene_of=scenes)
    for m in range(12):
        a, b = pairs[2 * m]["task"], pairs[2 * m + 1]["task"]
        assert a != b and scenes[a] == scenes[b]
    again = FramePairDataset([refs], None, 24, seed=2, sibling_share=1.0, scene_of=scenes)
    assert all(torch.equal(pairs[k]["frames"], again[k]["frames"]) for k in (0, 1, 7))
    # at 0.5 both kinds of pair occur; at 0 the samples are today's (independent draws)
    half = FramePairDataset([refs], None, 24, seed=2, sibling_share=0.5, scene_of=scenes)
    same_scene = [scenes[half[2 * m]["task"]] == scenes[half[2 * m + 1]["task"]] and
                  half[2 * m]["task"] != half[2 * m + 1]["task"] for m in range(40)]
    assert 0 < sum(same_scene) < 40
    plain = FramePairDataset([refs], None, 24, seed=2)
    assert all(torch.equal(plain[k]["frames"], FramePairDataset([refs], None, 24, seed=2, sibling_share=0.0,
                                                                scene_of=scenes)[k]["frames"]) for k in (0, 3))
    with pytest.raises(InputError, match="share a scene"):
        FramePairDataset([refs], None, 24, sibling_share=0.5, scene_of={"slide-left": "a", "slide-up": "b"})
    with pytest.raises(InputError, match="sibling_share"):
        FramePairDataset([refs], None, 24, sibling_share=1.5, scene_of=scenes)


def test_metaworld_scenes_pair_the_suite_families():
    from robomutual.envs.scenes import metaworld_scenes
    from robomutual.envs.tasks import families

    scenes = metaworld_scenes()
    for family, specs in families("ambiguous").items():
        assert len({scenes[s.name] for s in specs}) == 1, family
    assert scenes["drawer-open"] != scenes["window-open"] and scenes["reach"] != scenes["reach-wall"]
