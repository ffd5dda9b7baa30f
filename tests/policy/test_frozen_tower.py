"""The frozen-tower policy (profile cpu_frozen): the encoder's own ResNet, cut, frozen, its features cached once.

Properties: the tower computes exactly the encoder backbone's intermediate map; a batch of cached features gives the
loss the images give; training leaves the tower untouched and the checkpoint acts like the trained model; the heads'
standardisation is fitted on the training frames; wrong set-ups fail with a message that says what to change.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.embed import embed_dataset
from robomutual.encoders import EncoderConfig, MultimodalEncoder
from robomutual.errors import IncompatibleError, InputError
from robomutual.policy import Policy, TextPrompt
from robomutual.policy.checkpoint import load_policy
from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.data import ChunkDataset
from robomutual.policy.train import (
    TrainConfig,
    build_policy,
    cache_frozen_features,
    configure_frozen_tower,
    train,
)
from tests.conftest import run_killed_after_checkpoint, tiny_policy_config, write_square_episodes


@pytest.fixture(scope="module")
def resnet_data(tmp_path_factory):
    """Square episodes, a random-init ResNet18 encoder at 32 px (saved) and its embedding file."""
    root = tmp_path_factory.mktemp("frozen_data")
    write_square_episodes(root / "episodes", num_tasks=2, demos=3, length=8, size=32)
    torch.manual_seed(0)
    encoder = MultimodalEncoder(EncoderConfig(visual="resnet18", image_size=32)).eval()
    encoder.save(root / "encoder")
    embed_dataset(encoder, root / "episodes").save(root / "embeddings.safetensors")
    return {"episodes": root / "episodes", "encoder": root / "encoder", "embeddings": root / "embeddings.safetensors"}


def _frozen_policy(**kw) -> PolicyConfig:
    return tiny_policy_config(backbone="frozen", augment="none", feature_dim=32, goal_proj_dim=16,
                              goal_to_denoiser=True, goal_dropout=0.1, **kw)


def _cfg(data, out, **kw) -> TrainConfig:
    args = dict(dataset=str(data["episodes"]), embeddings=str(data["embeddings"]), encoder_dir=str(data["encoder"]),
                policy=_frozen_policy(), steps=3, batch_size=8, warmup_steps=1, log_every=1, save_every=3,
                output_dir=out, progress=False, threads=1, goal_check_every=0)
    args.update(kw)
    return TrainConfig(**args)


def _built(data):
    cfg = _cfg(data, None)
    encoder = MultimodalEncoder.load(data["encoder"]).eval()
    configure_frozen_tower(cfg.policy, encoder)
    chunks = ChunkDataset.load(data["episodes"], EmbeddingSet.load(data["embeddings"]), cfg.policy.chunk,
                               cfg.policy.image_size)
    model = build_policy(cfg, chunks, encoder)
    return model, chunks, encoder


def test_tower_is_the_encoder_backbone_up_to_its_layer3(resnet_data):
    model, chunks, encoder = _built(resnet_data)
    captured = {}
    backbone = encoder.visual_tower.backbone
    hook = backbone.layer3.register_forward_hook(lambda _m, _i, out: captured.update(map=out))
    frames = torch.from_numpy(chunks.agent[:5])
    with torch.no_grad():
        encoder.visual_tower(encoder.preprocess(frames))  # the encoder's own forward, independent of the tower
    hook.remove()
    torch.testing.assert_close(model.view_inputs(frames), captured["map"].flatten(1))
    assert captured["map"].shape[1:] == (256, 2, 2)
    assert not any(p.requires_grad for p in model.tower.parameters())
    model.train()
    assert not model.tower.training  # BatchNorm keeps the encoder's statistics even in a training policy


def test_cached_features_give_the_loss_the_images_give(resnet_data):
    model, chunks, _ = _built(resnet_data)
    model.eval()  # no dropout, no goal dropout: the two calls must see the same network
    images = chunks.batch(torch.arange(0, 40, 5), "visual")
    cache_frozen_features(model, chunks, fit_standardization=True, progress=False)
    cached = chunks.batch(torch.arange(0, 40, 5), "visual")
    assert "agent" not in cached and cached["agent_features"].shape == (8, 1024)
    a = model.per_sample_loss(images, torch.Generator().manual_seed(1))
    b = model.per_sample_loss(cached, torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b, rtol=1e-2, atol=1e-3)  # float16 cache


def test_standardisation_is_fitted_on_the_training_frames(resnet_data):
    model, chunks, _ = _built(resnet_data)
    cache_frozen_features(model, chunks, fit_standardization=True, progress=False)
    feats = chunks.wrist_features.double()
    torch.testing.assert_close(model.wrist_encoder.feature_mean.double(), feats.mean(0), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(model.wrist_encoder.feature_std.double(), feats.std(0) + 1e-3, rtol=1e-4, atol=1e-5)


def test_training_leaves_the_tower_and_the_checkpoint_acts_like_it(resnet_data, tmp_path):
    run = train(_cfg(resnet_data, tmp_path / "run", ema=0.5))
    ckpt = run / "checkpoints" / "last"
    loaded, meta = load_policy(ckpt)
    assert meta["policy"]["frozen_arch"] == "resnet18" and meta["policy"]["image_size"] == 32
    encoder = MultimodalEncoder.load(resnet_data["encoder"])
    tower = dict(loaded.tower.net.named_parameters())
    for name, value in encoder.visual_tower.backbone.layer3.named_parameters():
        assert torch.equal(tower[f"6.{name}"], value), name  # net[6] is layer3
    assert float(loaded.agent_encoder.feature_std.sub(1).abs().max()) > 0  # fitted, not the default ones
    obs = {"agentview": np.full((32, 32, 3), 90, np.uint8), "wrist": np.full((32, 32, 3), 30, np.uint8),
           "state": np.zeros(4, np.float32)}
    a, b = Policy.from_pretrained(ckpt, seed=3), Policy.from_pretrained(ckpt, seed=3)
    acts = [np.stack([p.select_action(obs, TextPrompt("move the square left")) for _ in range(3)]) for p in (a, b)]
    np.testing.assert_array_equal(*acts)
    assert np.isfinite(acts[0]).all() and acts[0].shape == (3, 4)


def test_overfitting_one_batch_of_cached_features_drops_the_loss(resnet_data):
    torch.manual_seed(0)
    model, chunks, _ = _built(resnet_data)
    cache_frozen_features(model, chunks, fit_standardization=True, progress=False)
    batch = chunks.batch(torch.arange(0, 48, 6), "visual")
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    losses = []
    model.eval()  # no dropout layers active, no goal dropout: a fixed objective
    for _ in range(150):
        loss = model.compute_loss(batch, generator=torch.Generator().manual_seed(0))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert min(losses[-10:]) < losses[0] / 10, (losses[0], losses[-10:])


def test_frozen_set_ups_that_cannot_work_are_refused(resnet_data, tiny_data, tmp_path):
    with pytest.raises(InputError, match="augment='none'"):
        tiny_policy_config(backbone="frozen", augment="shift")
    with pytest.raises(IncompatibleError, match="torchvision ResNet tower"):
        configure_frozen_tower(_frozen_policy(), MultimodalEncoder.load(tiny_data["encoder"]))  # small-cnn tower
    with pytest.raises(InputError, match="follows the encoder"):
        configure_frozen_tower(_frozen_policy(image_size=64), MultimodalEncoder.load(resnet_data["encoder"]))
    with pytest.raises(InputError, match="--encoder_dir"):
        train(_cfg(resnet_data, tmp_path / "x", encoder_dir=None))
    profile = PolicyConfig(profile="cpu_frozen")  # the profile's 64 px is not explicit: the encoder's size wins
    configure_frozen_tower(profile, MultimodalEncoder.load(resnet_data["encoder"]))
    assert profile.image_size == 32


def test_a_resumed_frozen_run_matches_an_uninterrupted_one(resnet_data, tmp_path, monkeypatch):
    import robomutual.policy.train as train_module

    straight = train(_cfg(resnet_data, tmp_path / "straight", steps=4, save_every=2))
    run_killed_after_checkpoint(lambda: train(_cfg(resnet_data, tmp_path / "killed", steps=4, save_every=2)),
                                train_module, monkeypatch, step=2)
    # the resumed run keeps the saved standardisation and tower, and re-caches the same features
    resumed = train(_cfg(resnet_data, tmp_path / "resumed", steps=4, save_every=2, resume=str(tmp_path / "killed")))
    a = load_policy(straight / "checkpoints" / "last")[0].state_dict()
    b = load_policy(resumed / "checkpoints" / "last")[0].state_dict()
    for key in a:
        assert torch.equal(a[key], b[key]), key
