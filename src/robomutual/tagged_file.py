"""Safetensors files that carry a JSON header naming their format, written atomically.

Our statistics and embedding files are safetensors (no pickles) whose metadata holds one JSON document under a
format key; a file without that key, or of another format version, is refused with a message naming it.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from robomutual.errors import InputError


def write_tagged(path: str | Path, tensors: dict[str, torch.Tensor], key: str, meta: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(tmp),
              metadata={key: json.dumps(meta, sort_keys=True)})
    tmp.replace(path)  # atomic: a reader never sees a half-written file
    return path


def read_tagged(path: str | Path, key: str, version: int, required: Iterable[str], what: str,
                how_to_make: str) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, JSON metadata) of a file written by ``write_tagged`` with format ``key`` and ``version``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist; create it with {how_to_make}")
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as exc:
        raise InputError(f"{path} is not a readable safetensors file ({exc})") from exc
    if key not in header:
        raise InputError(f"{path} has no '{key}' metadata: it is not a {what} written by robomutual")
    meta = json.loads(header[key])
    if meta.get("format_version") != version:
        raise InputError(f"{path} has {what} format version {meta.get('format_version')}, expected {version}")
    missing = set(required) - set(tensors)
    if missing:
        raise InputError(f"{path} lacks the tensors {sorted(missing)}")
    return tensors, meta
