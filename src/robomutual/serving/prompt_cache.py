"""Goal vectors by prompt content: a robot sends the same instruction (or goal picture) every step.

Keys are the text itself or a digest of the frames' bytes, shape and dtype, so two equal pictures share an
entry whatever array object carries them. Least recently used entries go first. One thread (the inference
worker) uses the cache, so it needs no lock.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Callable, Hashable

import numpy as np
import torch


def frame_digest(frame: np.ndarray) -> str:
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{frame.dtype.str}{frame.shape}".encode())
    h.update(np.ascontiguousarray(frame).data)
    return h.hexdigest()


class PromptCache:
    def __init__(self, max_entries: int = 1024) -> None:
        if max_entries < 1:
            raise ValueError(f"max_entries={max_entries} must be >= 1")
        self.max_entries = max_entries
        self._entries: OrderedDict[Hashable, torch.Tensor] = OrderedDict()
        self.hits = self.misses = 0

    def get(self, key: Hashable, compute: Callable[[], torch.Tensor]) -> tuple[torch.Tensor, bool]:
        """(goal vector, whether it was cached); ``compute`` runs only on a miss."""
        if key in self._entries:
            self._entries.move_to_end(key)
            self.hits += 1
            return self._entries[key], True
        value = compute()
        self.misses += 1
        self._entries[key] = value
        if len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)
        return value, False

    def __len__(self) -> int:
        return len(self._entries)
