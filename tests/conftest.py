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
