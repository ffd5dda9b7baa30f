"""Each checkpoint layout loads from a randomly initialised file built here in that exact layout."""

from __future__ import annotations

import open_clip
import pytest
import torch
from safetensors.torch import save_file
from torch import nn

from robomutual.encoders.checkpoints import load_strict, read_clip_state_dict
from robomutual.encoders.text import CLIPTextTower
from robomutual.encoders.visual import clip_visual_tower, resnet_tower
from robomutual.errors import IncompatibleError

TINY = {"embed_dim": 64, "vision_cfg": {"image_size": 64, "layers": [1, 1, 1, 1], "width": 16, "patch_size": None},
        "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1}}


@pytest.fixture(scope="module")
def clip() -> open_clip.model.CLIP:
    torch.manual_seed(0)
    model = open_clip.model.CLIP(**TINY, quick_gelu=True)
    for p in model.parameters():  # make every tensor distinctive so a wrong mapping cannot pass
        p.data.normal_(0, 0.02)
    return model.eval()


class _OpenAIArchive(nn.Module):
    """Same parameter names as OpenAI's CLIP TorchScript files, plus their three integer buffers."""

    def __init__(self, clip: nn.Module) -> None:
        super().__init__()
        for name, child in clip.named_children():
            setattr(self, name, child)
        for name, p in clip.named_parameters(recurse=False):
            self.register_parameter(name, p)
        self.register_buffer("input_resolution", torch.tensor(64))
        self.register_buffer("context_length", torch.tensor(77))
        self.register_buffer("vocab_size", torch.tensor(49408))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.logit_scale


def _write(layout: str, clip: nn.Module, path):
    state = clip.state_dict()
    if layout == "openai_torchscript":
        import copy

        archive = _OpenAIArchive(copy.deepcopy(clip)).half()  # OpenAI ships fp16 weights
        with pytest.warns(FutureWarning):
            traced = torch.jit.trace(archive, torch.ones(1, dtype=torch.half))
        traced.save(str(path))
    elif layout == "open_clip_safetensors":
        save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    elif layout == "open_clip_pt":
        torch.save({"state_dict": state, "epoch": 3}, path)
    elif layout == "decisionnce":
        torch.save({"model": {f"module.model.{k}": v for k, v in state.items()}, "optimizer": {}, "step": 7}, path)
    return path


@pytest.mark.parametrize("layout", ["openai_torchscript", "open_clip_safetensors", "open_clip_pt", "decisionnce"])
def test_every_layout_loads_both_towers_exactly(tmp_path, clip, layout):
    suffix = ".safetensors" if layout == "open_clip_safetensors" else ".pt"
    path = _write(layout, clip, tmp_path / f"ckpt{suffix}")
    _, seen_layout = read_clip_state_dict(path)
    assert seen_layout == {"openai_torchscript": "openai_torchscript", "decisionnce": "decisionnce"}.get(layout, "open_clip")
    reference = clip.state_dict()
    text = CLIPTextTower(TINY, path)
    for k, v in text.state_dict().items():
        ref = reference[k].half().float() if layout == "openai_torchscript" else reference[k]
        assert torch.equal(v, ref), k
    visual = clip_visual_tower(TINY, 64, path)
    for k, v in visual.backbone.state_dict().items():
        ref = reference[f"visual.{k}"]
        ref = ref.half().float() if layout == "openai_torchscript" and ref.is_floating_point() else ref
        assert torch.equal(v, ref), k


def test_clip_text_tower_matches_open_clip(tmp_path, clip):
    path = _write("open_clip_safetensors", clip, tmp_path / "c.safetensors")
    tower = CLIPTextTower(TINY, path)
    texts = ["open the drawer", "turn on the tap"]
    ours = tower(texts)
    ref = clip.encode_text(open_clip.tokenizer.tokenize(texts))
    torch.testing.assert_close(ours, ref, atol=1e-5, rtol=1e-5)


def test_mismatched_checkpoint_lists_the_keys(tmp_path, clip):
    state = clip.state_dict()
    state.pop("ln_final.weight")
    state["text_projection_extra"] = torch.zeros(2)
    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp_path / "bad.safetensors"))
    with pytest.raises(IncompatibleError, match=r"missing keys: ln_final\.weight.*unexpected keys: text_projection_extra"):
        CLIPTextTower(TINY, tmp_path / "bad.safetensors")


def test_resnet_weights_load_strictly(tmp_path):
    import torchvision

    net = torchvision.models.resnet18(weights=None)
    torch.save(net.state_dict(), tmp_path / "r18.pth")
    tower = resnet_tower("resnet18", 32, tmp_path / "r18.pth")
    assert torch.equal(tower.backbone.conv1.weight, net.conv1.weight)
    broken = {k: v for k, v in net.state_dict().items() if k != "layer1.0.conv1.weight"}
    torch.save(broken, tmp_path / "broken.pth")
    with pytest.raises(IncompatibleError, match=r"missing keys: layer1\.0\.conv1\.weight"):
        resnet_tower("resnet18", 32, tmp_path / "broken.pth")
    with pytest.raises(IncompatibleError, match="shape mismatches"):
        load_strict(nn.Linear(3, 4), {"weight": torch.zeros(4, 5), "bias": torch.zeros(4)}, "test")


def test_pickled_code_is_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("ran code",))

    torch.save({"model": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="weights_only=True"):
        read_clip_state_dict(tmp_path / "evil.pt")
