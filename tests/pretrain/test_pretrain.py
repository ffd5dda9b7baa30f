"""Pretraining end to end on a tiny synthetic corpus: the loss falls, resume is exact, DDP equals one process."""

from __future__ import annotations

import json

import pytest
import torch

import robomutual.pretrain.train as train_module
from robomutual.distributed import DistInfo
from robomutual.encoders import EncoderConfig, MultimodalEncoder
from robomutual.encoders.text import TextTower
from robomutual.encoders.visual import small_cnn_tower
from robomutual.errors import InputError
from robomutual.pretrain.train import PretrainConfig, contrastive_loss, pretrain
from tests.conftest import run_killed_after_checkpoint, write_square_episodes


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    folder = tmp_path_factory.mktemp("squares")
    write_square_episodes(folder, num_tasks=4, demos=4, length=8, size=32)
    return folder


def _cfg(corpus, out, **kw):
    args = dict(datasets=[str(corpus)], encoder=EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8),
                batch_size=8, steps=40, lr=3e-3, warmup_steps=2, log_every=1, save_every=1000, num_workers=0,
                output_dir=out, progress=False, threads=1)
    args.update(kw)
    return PretrainConfig(**args)


def _history(run_dir):
    return [json.loads(line) for line in (run_dir / "history.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("recipe", ["scratch", "decisionnce"])
def test_loss_falls_on_a_tiny_corpus(corpus, tmp_path, recipe):
    run = pretrain(_cfg(corpus, tmp_path / "run", recipe=recipe))
    losses = [h["loss"] for h in _history(run)]
    assert len(losses) == 40
    first, last = sum(losses[:8]) / 8, sum(losses[-8:]) / 8
    assert last < 0.7 * first, (first, last)
    assert MultimodalEncoder.load(run / "encoder").identity.architecture == "minilm+small-cnn@32"


def test_resume_continues_exactly(corpus, tmp_path, monkeypatch):
    straight = pretrain(_cfg(corpus, tmp_path / "straight", steps=6, save_every=3))
    # killed right after the checkpoint at step 3
    run_killed_after_checkpoint(lambda: pretrain(_cfg(corpus, tmp_path / "killed", steps=6, save_every=3)),
                                train_module, monkeypatch, step=3)
    resumed = pretrain(_cfg(corpus, tmp_path / "resumed", steps=6, save_every=3, resume=str(tmp_path / "killed")))
    a = MultimodalEncoder.load(straight / "encoder").visual_tower.state_dict()
    b = MultimodalEncoder.load(resumed / "encoder").visual_tower.state_dict()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert (tmp_path / "killed" / "checkpoints" / "last").resolve().name == "000003"


class _NoText(TextTower):
    """A weightless text tower: the DDP test feeds text embeddings directly."""

    name, dim = "none", 16

    def __init__(self):
        super().__init__()


def _encoder(seed: int) -> MultimodalEncoder:
    torch.manual_seed(seed)
    return MultimodalEncoder(EncoderConfig(visual="small-cnn", image_size=32), text_tower=_NoText(),
                             visual_tower=small_cnn_tower(16, width=8))


def _batch():
    g = torch.Generator().manual_seed(1)
    return torch.rand(8, 2, 3, 32, 32, generator=g), torch.randn(8, 16, generator=g)


def _ddp_worker(rank: int, world: int, init_file: str, out_file: str) -> None:
    torch.distributed.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    torch.set_num_threads(1)
    encoder = _encoder(0)
    model = torch.nn.parallel.DistributedDataParallel(encoder.visual_tower)
    frames, text = _batch()
    per = frames.shape[0] // world
    local = slice(rank * per, (rank + 1) * per)
    loss = contrastive_loss(model, encoder, frames[local], text[local], DistInfo(rank, world))
    loss.backward()
    if rank == 0:
        torch.save({"loss": loss.detach(), "grads": {n: p.grad for n, p in encoder.visual_tower.named_parameters()}},
                   out_file)
    torch.distributed.destroy_process_group()


def test_two_process_gloo_equals_one_process(tmp_path):
    torch.multiprocessing.spawn(_ddp_worker, args=(2, str(tmp_path / "init"), str(tmp_path / "ddp.pt")), nprocs=2)
    ddp = torch.load(tmp_path / "ddp.pt", weights_only=True)
    encoder = _encoder(0)
    frames, text = _batch()
    loss = contrastive_loss(encoder.visual_tower, encoder, frames, text, DistInfo())
    loss.backward()
    torch.testing.assert_close(ddp["loss"], loss.detach(), atol=1e-5, rtol=1e-5)
    for name, p in encoder.visual_tower.named_parameters():
        torch.testing.assert_close(ddp["grads"][name], p.grad, atol=1e-5, rtol=1e-4, msg=name)


def test_config_errors():
    with pytest.raises(ValueError, match="loss='x'"):
        PretrainConfig(loss="x")
    with pytest.raises(ValueError, match="batch_size=1"):
        PretrainConfig(batch_size=1)


def test_recipe_presets_fill_only_the_fields_not_given():
    """The default recipe is the one that works from random init; `decisionnce` sets DecisionNCE's settings, and a
    flag given explicitly wins over the recipe, through the constructor and through the command line."""
    from draccus.argparsing import ArgumentParser

    from robomutual.pretrain.train import PRETRAIN_RECIPES

    default = PretrainConfig()
    for key, value in PRETRAIN_RECIPES["scratch"].items():
        assert getattr(default, key) == value, key
    dnce = PretrainConfig(recipe="decisionnce", brightness=0.1)
    assert (dnce.logit_scale, dnce.learn_logit_scale, dnce.mask_same_instruction, dnce.endpoint_prob,
            dnce.crop_scale_min) == (100.0, False, False, 0.0, 0.2)
    assert dnce.brightness == 0.1
    parsed = ArgumentParser(PretrainConfig).parse_args(["--recipe=decisionnce", "--endpoint_prob=0.5"])
    assert (parsed.logit_scale, parsed.endpoint_prob, parsed.brightness) == (100.0, 0.5, 0.5)
    with pytest.raises(InputError, match="recipe='clip'"):
        PretrainConfig(recipe="clip")


def test_resume_refuses_other_loss_or_data_settings(corpus, tmp_path):
    """Resuming with another recipe (here: DecisionNCE's random frame pairs instead of (first, last)) is refused,
    naming the setting, instead of continuing another recipe from the checkpoint's weights."""
    pretrain(_cfg(corpus, tmp_path / "first", steps=2, save_every=1))
    with pytest.raises(InputError, match=r"endpoint_prob=1\.0 there, 0\.0 here"):
        pretrain(_cfg(corpus, tmp_path / "again", steps=4, resume=str(tmp_path / "first"), recipe="decisionnce"))
    with pytest.raises(InputError, match=r"sibling_share=0\.0 there, 0\.5 here"):
        pretrain(_cfg(corpus, tmp_path / "again", steps=4, resume=str(tmp_path / "first"), sibling_share=0.5,
                      sibling_scenes=str(_scenes(tmp_path))))
    from robomutual.data.keys import DataKeys

    with pytest.raises(InputError, match="dataset keys"):
        pretrain(_cfg(corpus, tmp_path / "again", steps=4, resume=str(tmp_path / "first"),
                      keys=DataKeys(rotate180=True)))


def _scenes(tmp_path):
    import json

    path = tmp_path / "scenes.json"
    path.write_text(json.dumps({"slide-left": "horizontal", "slide-right": "horizontal"}))
    return path


def test_pretraining_with_sibling_pairs_and_task_masking_runs(corpus, tmp_path):
    import math

    run = pretrain(_cfg(corpus, tmp_path / "sib", steps=6, sibling_share=1.0, sibling_scenes=str(_scenes(tmp_path)),
                        mask_same_task=True))
    losses = [json.loads(line)["loss"] for line in (run / "history.jsonl").read_text().splitlines()]
    assert len(losses) == 6 and all(math.isfinite(x) for x in losses)
    with pytest.raises(InputError, match="neither 'metaworld' nor a JSON file"):
        pretrain(_cfg(corpus, tmp_path / "bad", steps=1, sibling_share=0.5, sibling_scenes="nowhere.json"))
