"""The runtime: bf16 only where the CPU has it (the detection, the note when it is asked for anyway, the CPU
defaults), and --device resolution."""

from __future__ import annotations

import pytest
import torch

from robomutual import runtime


def test_native_bf16_follows_the_cpu_flags(monkeypatch, capsys):
    for avx512_bf16, amx, expected in ((False, False, False), (True, False, True), (False, True, True)):
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda v=avx512_bf16: v)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda v=amx: v)
        assert runtime.native_bf16() is expected
        runtime.warn_if_emulated_bf16(True)
        assert ("emulated" in capsys.readouterr().out) is not expected
    runtime.warn_if_emulated_bf16(False)
    runtime.warn_if_emulated_bf16(True, "cuda")  # GPUs: not this check's business
    assert capsys.readouterr().out == ""


def test_cpu_defaults_use_bf16_only_where_native():
    from robomutual.experiments.grid import EncoderSpec
    from robomutual.policy.configuration import PolicyConfig

    native = runtime.native_bf16()
    assert PolicyConfig(profile="cpu").bf16 is native and PolicyConfig(profile="cpu_resnet").bf16 is native
    assert EncoderSpec().pretrain["bf16"] is native
    assert PolicyConfig(profile="cpu", bf16=True).bf16 is True  # asked for explicitly: kept


def test_device_auto_is_the_cpu_without_cuda_and_cuda_is_refused_naming_the_fix(monkeypatch):
    import torch

    from robomutual.errors import InputError
    from robomutual.runtime import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu") and resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(InputError, match=r"no CUDA device.*--device=cpu"):
        resolve_device("cuda")
    with pytest.raises(InputError, match="no CUDA device"):
        resolve_device("cuda:1")
    with pytest.raises(InputError, match=r"device='tpu'"):
        resolve_device("tpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")
