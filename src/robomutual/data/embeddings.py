"""The embedding file: every prompt of a dataset, embedded once, with the encoder that embedded it.

One safetensors file holds the visual-goal embeddings (phi_V(last) - phi_V(first) of each demo) and the text
embeddings (each instruction and paraphrase), their task labels, and in its JSON header the task names,
the instruction strings, the demo of each visual goal with its fingerprint, and the encoder identity. Policy
training and the gap tools read this file instead of running the encoder.

Demos are named by file and demo (``file.hdf5:demo_3``), which another folder can repeat with other content;
the fingerprint (``demo_fingerprint``) lets policy training refuse embeddings of a different dataset.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from robomutual.data.demo import Demo
from robomutual.encoders.identity import EncoderIdentity
from robomutual.errors import InputError
from robomutual.tagged_file import read_tagged, write_tagged
from robomutual.tensor_checks import check_embeddings

FORMAT_KEY = "robomutual.embeddings"
FORMAT_VERSION = 1
TENSOR_KEYS = ("visual", "visual_task", "text", "text_task")


def demo_fingerprint(first_frame: np.ndarray, last_frame: np.ndarray, actions: np.ndarray) -> str:
    """Identity of one demo: its length and a digest of its first and last agent-view frames and its actions.

    Cheap on purpose (two frames, the small action array; hashing every frame would cost about as much as
    decoding the dataset), yet it changes with any re-generated demo: a new seed moves the first frame.
    """
    digest = hashlib.sha256()
    for array in (first_frame, last_frame, actions):
        array = np.ascontiguousarray(array)
        digest.update(f"{array.dtype.str}{array.shape}".encode())  # so that equal bytes of another shape differ
        digest.update(array.tobytes())
    return f"T{len(actions)}:{digest.hexdigest()[:24]}"


def fingerprint_of(demo: Demo) -> str:
    """``demo_fingerprint`` of a demo not yet decoded: only its first and last agent-view frames are read."""
    return demo_fingerprint(*demo.endpoints(), demo.actions())


@dataclass
class EmbeddingSet:
    """Visual-goal and text embeddings of one dataset, labelled by task index into ``task_names``."""

    visual: torch.Tensor
    visual_task: torch.Tensor
    text: torch.Tensor
    text_task: torch.Tensor
    task_names: list[str]
    instructions: list[str]
    encoder: EncoderIdentity
    visual_episode: list[str] = field(default_factory=list)
    text_is_canonical: list[bool] = field(default_factory=list)
    # Row in ``text`` of each visual goal's own instruction, where demos of one task carry different texts
    # (synthetic captions); empty: every demo's instruction is its task's canonical one.
    visual_text_row: list[int] = field(default_factory=list)
    # ``demo_fingerprint`` of each visual goal's demo; empty in files written before it was recorded
    visual_fingerprint: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        check_embeddings(self.visual, "visual")
        check_embeddings(self.text, "text", dim=self.visual.shape[1])
        if self.encoder.dim != self.dim:
            raise InputError(f"embeddings have dimension {self.dim} but the encoder identity says {self.encoder.dim}")
        self.visual_task = torch.as_tensor(self.visual_task, dtype=torch.long)
        self.text_task = torch.as_tensor(self.text_task, dtype=torch.long)
        for name, labels, rows in (("visual_task", self.visual_task, self.visual), ("text_task", self.text_task, self.text)):
            if labels.shape != (rows.shape[0],):
                raise InputError(f"{name} must have shape ({rows.shape[0]},), got {tuple(labels.shape)}")
            if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= len(self.task_names)):
                raise InputError(f"{name} holds indices outside [0, {len(self.task_names)}) of task_names")
        if len(self.instructions) != self.text.shape[0]:
            raise InputError(f"{len(self.instructions)} instructions for {self.text.shape[0]} text embeddings")
        if self.visual_episode and len(self.visual_episode) != self.visual.shape[0]:
            raise InputError(f"{len(self.visual_episode)} episode names for {self.visual.shape[0]} visual embeddings")
        if self.visual_fingerprint and len(self.visual_fingerprint) != self.visual.shape[0]:
            raise InputError(f"{len(self.visual_fingerprint)} demo fingerprints for {self.visual.shape[0]} visual embeddings")
        if self.text_is_canonical and len(self.text_is_canonical) != self.text.shape[0]:
            raise InputError(f"{len(self.text_is_canonical)} canonical flags for {self.text.shape[0]} text embeddings")
        if self.visual_text_row:
            if len(self.visual_text_row) != self.visual.shape[0]:
                raise InputError(f"{len(self.visual_text_row)} instruction rows for {self.visual.shape[0]} visual goals")
            bad = [r for r in self.visual_text_row if not 0 <= r < self.text.shape[0]]
            if bad:
                raise InputError(f"visual_text_row holds rows {bad[:5]} outside [0, {self.text.shape[0]}) of text")

    @property
    def dim(self) -> int:
        return int(self.visual.shape[1])

    def save(self, path: str | Path) -> Path:
        meta = {
            "format_version": FORMAT_VERSION,
            "task_names": self.task_names,
            "instructions": self.instructions,
            "visual_episode": self.visual_episode,
            "text_is_canonical": self.text_is_canonical,
            "visual_text_row": self.visual_text_row,
            "visual_fingerprint": self.visual_fingerprint,
            "encoder": self.encoder.to_dict(),
        }
        return write_tagged(path, {k: getattr(self, k) for k in TENSOR_KEYS}, FORMAT_KEY, meta)

    @classmethod
    def load(cls, path: str | Path) -> EmbeddingSet:
        tensors, meta = read_tagged(path, FORMAT_KEY, FORMAT_VERSION, TENSOR_KEYS, "embedding file",
                                    "`robomutual embed`")
        return cls(
            visual=tensors["visual"], visual_task=tensors["visual_task"],
            text=tensors["text"], text_task=tensors["text_task"],
            task_names=list(meta["task_names"]), instructions=list(meta["instructions"]),
            encoder=EncoderIdentity.from_dict(meta["encoder"]),
            visual_episode=list(meta.get("visual_episode", [])),
            text_is_canonical=[bool(b) for b in meta.get("text_is_canonical", [])],
            visual_text_row=[int(r) for r in meta.get("visual_text_row", [])],
            visual_fingerprint=[str(f) for f in meta.get("visual_fingerprint", [])],
        )
