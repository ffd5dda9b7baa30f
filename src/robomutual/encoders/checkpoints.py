"""Reading weights from the checkpoint layouts users hold, safely and strictly.

- OpenAI CLIP TorchScript archives (``RN50.pt``): ``torch.jit.load(...).state_dict()``, less the
  ``input_resolution`` / ``context_length`` / ``vocab_size`` entries, cast from fp16 to fp32.
- open_clip state dicts (``.safetensors``, or ``.pt``/``.bin`` read with ``weights_only=True``), optionally
  under a ``state_dict`` key.
- DecisionNCE ``.pth`` files: a dict whose ``model`` entry is an OpenAI-layout CLIP state dict, keys possibly
  prefixed by ``module.`` (DDP) and/or ``model.``.

Untrusted pickles are never unpickled: plain ``torch.load`` runs with ``weights_only=True``.
"""

from __future__ import annotations

import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors.torch import load_file

from robomutual.errors import IncompatibleError, InputError

OPENAI_EXTRA_KEYS = ("input_resolution", "context_length", "vocab_size")
PREFIXES = ("module.", "model.")


def _is_torchscript(path: Path) -> bool:
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as zf:
        return any(name.endswith("constants.pkl") or "/code/" in name for name in zf.namelist())


def strip_prefixes(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Remove leading ``module.`` / ``model.`` (in any order, repeatedly) from every key."""
    out = {}
    for key, value in state.items():
        changed = True
        while changed:
            changed = False
            for prefix in PREFIXES:
                if key.startswith(prefix):
                    key, changed = key[len(prefix):], True
        out[key] = value
    return out


def read_clip_state_dict(path: str | Path) -> tuple[dict[str, torch.Tensor], str]:
    """(state dict in open_clip / OpenAI naming, fp32; layout name) of a CLIP checkpoint file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"CLIP checkpoint {path} does not exist; pass the path of a local weights file")
    if path.suffix == ".safetensors":
        state, layout = load_file(str(path)), "open_clip"
    elif _is_torchscript(path):
        with warnings.catch_warnings():  # torch marks jit as deprecated; OpenAI's files are TorchScript anyway
            warnings.simplefilter("ignore", FutureWarning)
            module = torch.jit.load(str(path), map_location="cpu")
        state = {k: v for k, v in module.state_dict().items() if k not in OPENAI_EXTRA_KEYS}
        layout = "openai_torchscript"
    else:
        try:
            obj = torch.load(str(path), map_location="cpu", weights_only=True)
        except Exception as exc:
            raise InputError(f"{path} could not be read with torch.load(weights_only=True) ({exc}); "
                             "convert it to safetensors or a plain state dict") from exc
        if not isinstance(obj, Mapping):
            raise InputError(f"{path} holds a {type(obj).__name__}, not a state dict")
        if "model" in obj and isinstance(obj["model"], Mapping):
            state, layout = dict(obj["model"]), "decisionnce"
        elif "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
            state, layout = dict(obj["state_dict"]), "open_clip"
        else:
            state, layout = dict(obj), "open_clip"
        state = {k: v for k, v in strip_prefixes(state).items() if k not in OPENAI_EXTRA_KEYS}
    bad = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise InputError(f"{path}: entries {bad[:5]} are not tensors")
    return {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}, layout


def subset(state: Mapping[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    """Entries under ``prefix`` with the prefix removed."""
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def load_strict(module: torch.nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """``load_state_dict`` that lists missing keys, unexpected keys and shape mismatches in its error."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = sorted(f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                    for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    if missing or unexpected or shapes:
        def show(items: list[str]) -> str:
            return ", ".join(items[:20]) + (f" ... ({len(items)} in all)" if len(items) > 20 else "")
        parts = [f"missing keys: {show(missing)}" if missing else "",
                 f"unexpected keys: {show(unexpected)}" if unexpected else "",
                 f"shape mismatches: {show(shapes)}" if shapes else ""]
        raise IncompatibleError(f"{source} does not match {type(module).__name__}; "
                                + "; ".join(p for p in parts if p)
                                + ". Check that the checkpoint is for this architecture.")
    module.load_state_dict(dict(state), strict=True)
