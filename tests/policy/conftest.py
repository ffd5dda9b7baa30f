"""A tiny real pipeline for policy tests: square episodes -> small-CNN encoder -> embedding file."""

from __future__ import annotations

import pytest
import torch

from robomutual.embed import embed_dataset
from robomutual.encoders import EncoderConfig, MultimodalEncoder
from robomutual.policy.configuration import PolicyConfig
from tests.conftest import write_square_episodes


def tiny_policy_config(**kw) -> PolicyConfig:
    args = dict(profile="custom", backbone="resnet18", image_size=32, chunk=4, mlp_width=64, mlp_blocks=1,
                diffusion_steps=5, ddim_steps=3, time_dim=32, bf16=False, channels_last=False, augment="shift")
    args.update(kw)
    return PolicyConfig(**args)


@pytest.fixture(scope="package")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("policy_data")
    write_square_episodes(root / "episodes", num_tasks=2, demos=3, length=8, size=32)
    torch.manual_seed(0)
    encoder = MultimodalEncoder(EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)).eval()
    encoder.save(root / "encoder")
    embed_dataset(encoder, root / "episodes").save(root / "embeddings.safetensors")
    return {"episodes": root / "episodes", "encoder": root / "encoder", "embeddings": root / "embeddings.safetensors"}
