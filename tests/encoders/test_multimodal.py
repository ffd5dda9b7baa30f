"""MultimodalEncoder: goals, persistence, identity and input checks (real MiniLM text tower)."""

from __future__ import annotations

import json

import pytest
import torch

from robomutual.encoders import EncoderConfig, MultimodalEncoder
from robomutual.errors import IncompatibleError, InputError


@pytest.fixture(scope="module")
def encoder() -> MultimodalEncoder:
    torch.manual_seed(0)
    return MultimodalEncoder(EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)).eval()


def test_visual_goal_is_difference_of_frame_embeddings(encoder):
    g = torch.Generator().manual_seed(0)
    first = torch.randint(0, 256, (3, 40, 40, 3), dtype=torch.uint8, generator=g)
    last = torch.randint(0, 256, (3, 40, 40, 3), dtype=torch.uint8, generator=g)
    goal = encoder.encode_visual_goal(first, last)
    torch.testing.assert_close(goal, encoder.encode_frames(last) - encoder.encode_frames(first), atol=1e-5, rtol=1e-5)
    assert goal.shape == (3, 384) and encoder.encode_text(["open the drawer"]).shape == (1, 384)
    # uint8 HWC and float CHW inputs are the same picture
    torch.testing.assert_close(encoder.encode_frames(first), encoder.encode_frames(first.permute(0, 3, 1, 2) / 255.0))


def test_text_tower_is_frozen_and_minilm_is_real(encoder):
    assert not any(p.requires_grad for p in encoder.text_tower.parameters())
    a, b, c = torch.nn.functional.normalize(encoder.encode_text(["open the drawer", "close the drawer", "turn on the tap"]))
    assert float(a @ b) > 0.85 > float(a @ c)  # all-MiniLM-L6-v2's known behaviour, not random weights


def test_save_load_round_trip(tmp_path, encoder):
    encoder.save(tmp_path / "enc")
    loaded = MultimodalEncoder.load(tmp_path / "enc").eval()
    assert loaded.identity == encoder.identity
    frames = torch.randint(0, 256, (2, 32, 32, 3), dtype=torch.uint8)
    assert torch.equal(loaded.encode_frames(frames), encoder.encode_frames(frames))


def test_load_refuses_changed_weights_and_text_tower(tmp_path, encoder):
    encoder.save(tmp_path / "enc")
    meta = json.loads((tmp_path / "enc" / "config.json").read_text())
    meta["identity"]["checksum"] = "0" * 16
    (tmp_path / "enc" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(IncompatibleError, match="recorded"):
        MultimodalEncoder.load(tmp_path / "enc")
    meta["text_checksum"] = "feedfacefeedface"
    (tmp_path / "enc" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(IncompatibleError, match="the text model changed"):
        MultimodalEncoder.load(tmp_path / "enc")
    with pytest.raises(FileNotFoundError, match="is not a saved encoder"):
        MultimodalEncoder.load(tmp_path / "nothing")


def test_identity_follows_the_weights(encoder):
    other = MultimodalEncoder(encoder.config, text_tower=encoder.text_tower)
    assert other.identity.architecture == encoder.identity.architecture
    assert other.identity != encoder.identity  # different random visual weights


@pytest.mark.parametrize(("kwargs", "match"), [({"text": "bert"}, "text='bert'"), ({"visual": "vit"}, "visual='vit'"),
                                               ({"text": "clip"}, "clip_checkpoint"),
                                               ({"visual": "clip-rn50", "image_size": 96}, "image_size=224")])
def test_config_errors(kwargs, match):
    with pytest.raises(InputError, match=match):
        EncoderConfig(**kwargs)


def test_bad_frames_fail(encoder):
    with pytest.raises(InputError, match=r"\(N, H, W, 3\)"):
        encoder.encode_frames(torch.zeros(32, 32, 3, dtype=torch.uint8))
    with pytest.raises(InputError, match="float images"):
        encoder.encode_frames(torch.zeros(1, 32, 32, 3))


def test_small_cnn_width_must_suit_its_group_norm():
    import pytest

    from robomutual.encoders import EncoderConfig
    from robomutual.errors import InputError

    with pytest.raises(InputError, match="small_cnn_width=12"):
        EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=12)
