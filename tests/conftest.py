"""Shared fixtures: synthetic embeddings with a known modality gap."""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
torch.set_num_threads(1)

from robomutual.data.embeddings import EmbeddingSet  # noqa: E402
from robomutual.encoders.identity import EncoderIdentity  # noqa: E402


def make_gapped_embeddings(num_tasks: int = 6, per_task: int = 8, paraphrases: int = 3, dim: int = 32,
                           offset: float = 3.0, seed: int = 0) -> EmbeddingSet:
    """Two modalities that share a task direction each but sit around different constant offsets.

    Raw cosine retrieval is dominated by the offsets; subtracting each modality's mean recovers the tasks.
    """
    g = torch.Generator().manual_seed(seed)
    task_dirs = torch.randn(num_tasks, dim, generator=g)
    visual_offset = offset * torch.randn(dim, generator=g)
    text_offset = offset * torch.randn(dim, generator=g)
    visual_task = torch.arange(num_tasks).repeat_interleave(per_task)
    text_task = torch.arange(num_tasks).repeat_interleave(paraphrases)
    visual = task_dirs[visual_task] + 0.3 * torch.randn(len(visual_task), dim, generator=g) + visual_offset
    text = task_dirs[text_task] + 0.3 * torch.randn(len(text_task), dim, generator=g) + text_offset
    names = [f"task-{i}" for i in range(num_tasks)]
    return EmbeddingSet(
        visual=visual, visual_task=visual_task, text=text, text_task=text_task, task_names=names,
        instructions=[f"do task {int(t)} (variant {i % paraphrases})" for i, t in enumerate(text_task)],
        encoder=EncoderIdentity("synthetic", dim, f"seed{seed}"),
        visual_episode=[f"task-{int(t)}/demo_{i}" for i, t in enumerate(visual_task)],
        text_is_canonical=[i % paraphrases == 0 for i in range(len(text_task))],
    )


@pytest.fixture
def gapped() -> EmbeddingSet:
    return make_gapped_embeddings()


SQUARE_TASKS = {"slide-left": ("move the square to the left", -1), "slide-right": ("move the square to the right", 1),
                "slide-up": ("push the square upward", -2), "slide-down": ("pull the square down", 2)}


def write_square_episodes(folder, num_tasks: int = 2, demos: int = 4, length: int = 8, size: int = 32,
                          seed: int = 0, wrist: bool = True):
    """Episode files in our LIBERO layout where a bright square slides one way per task (a tiny, learnable corpus)."""
    import numpy as np

    from robomutual.envs.episode_file import Episode, EpisodeFileWriter

    rng = np.random.default_rng(seed)
    paths = []
    for name, (text, direction) in list(SQUARE_TASKS.items())[:num_tasks]:
        writer = EpisodeFileWriter(folder / f"{name}_demo.hdf5", f"{name}-v0", text, {"task": name})
        for d in range(demos):
            ep = Episode(seed=d)
            cy, cx = rng.integers(size // 3, 2 * size // 3, size=2)
            for t in range(length):
                img = np.full((size, size, 3), 40, dtype=np.uint8)
                shift = round(t * (size // 4) / max(1, length - 1))
                y = cy + (shift if abs(direction) == 2 else 0) * np.sign(direction)
                x = cx + (shift if abs(direction) == 1 else 0) * np.sign(direction)
                img[max(0, y - 3):y + 3, max(0, x - 3):x + 3] = (250, 220, 40)
                ep.frames.setdefault("agentview", []).append(img)
                if wrist:
                    ep.frames.setdefault("wrist", []).append(img[::-1].copy())
                ep.actions.append(np.array([direction, 0, 0, 0], dtype=np.float32) * 0.1)
                ep.rewards.append(0.0)
                ep.states.append(np.zeros(4))
                ep.robot_states.append(np.array([x, y, 0, 0], dtype=np.float32) / size)
                ep.joint_states.append(np.zeros(7))
            ep.success = True
            writer.add(ep)
        paths.append(writer.close())
    return paths


def tiny_policy_config(**kw):
    """A policy small enough to train in seconds on 32 px images."""
    from robomutual.policy.configuration import PolicyConfig

    args = dict(profile="custom", backbone="resnet18", image_size=32, chunk=4, mlp_width=64, mlp_blocks=1,
                diffusion_steps=5, ddim_steps=3, time_dim=32, bf16=False, channels_last=False, augment="shift")
    args.update(kw)
    return PolicyConfig(**args)


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    """Square episodes -> a small-CNN encoder (saved) -> its embedding file."""
    from robomutual.embed import embed_dataset
    from robomutual.encoders import EncoderConfig, MultimodalEncoder

    root = tmp_path_factory.mktemp("policy_data")
    write_square_episodes(root / "episodes", num_tasks=2, demos=3, length=8, size=32)
    torch.manual_seed(0)
    encoder = MultimodalEncoder(EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)).eval()
    encoder.save(root / "encoder")
    embed_dataset(encoder, root / "episodes").save(root / "embeddings.safetensors")
    return {"episodes": root / "episodes", "encoder": root / "encoder", "embeddings": root / "embeddings.safetensors"}


def run_killed_after_checkpoint(run, module, monkeypatch, step: int) -> None:
    """``run()`` with ``module.save_checkpoint`` raising KeyboardInterrupt right after it saved ``step``: a run
    killed there, whose checkpoint a resumed run starts from. ``save_checkpoint`` is restored afterwards."""
    real_save = module.save_checkpoint

    def save_then_die(run_dir, at, write):
        path = real_save(run_dir, at, write)
        if at == step:
            raise KeyboardInterrupt
        return path

    monkeypatch.setattr(module, "save_checkpoint", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        run()
    monkeypatch.setattr(module, "save_checkpoint", real_save)
