"""A policy's goal bank: its training demos' goals in both modalities, kept with the checkpoint, so that a prompt of
the modality the policy was NOT trained on can be projected into the goals it was trained on.

Robo-MUTUAL closes the gap by collapse (and trains through it with corruption); a prompt of the other modality
still arrives where no training goal ever was: on the quickstart's encoder a canonical instruction's cosine with its
own task's mean training goal is 0.55 after centralize, where the training goals sit at 0.88. The projection of
DeCap (Li et al., ICLR 2023; ``gap.ops.memory_projection``) replaces the prompt's goal vector with a softmax-weighted
mix of the training goals, so it arrives among them (``docs/method.md``, "Prompt projection"):

- ``bank``: the weights are the prompt's cosines with the training goals themselves (after the policy's collapse):
  only the encoder's cross-modal alignment is used, and only the goals the policy was trained on;
- ``paired``: the weights are the prompt's cosines with the same training demos' embeddings in the prompt's own
  modality (a visual prompt finds the training demos whose goals look like it and takes their instructions).
  It needs the training demos in both modalities: a text-trained policy's demos always have their frames; a
  visual-trained policy's demos have instructions where its dataset records them.

``goal_bank.safetensors``: the raw encoder embeddings of every training demo's visual goal ("visual", (M, D)) and
its instruction ("text", (M, D)), row i for demo i, and their tasks and demo names in the header.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.errors import InputError
from robomutual.gap.ops import memory_projection
from robomutual.prompt_projection import ProjectionConfig
from robomutual.tagged_file import read_tagged, write_tagged

BANK_FILE = "goal_bank.safetensors"
FORMAT_KEY = "robomutual.goal_bank"
FORMAT_VERSION = 1


@dataclass
class GoalBank:
    visual: torch.Tensor  # (M, D) raw visual-goal embedding of each training demo
    text: torch.Tensor  # (M, D) raw embedding of each training demo's instruction
    tasks: list[str]  # (M,) each demo's task
    demos: list[str] = field(default_factory=list)  # (M,) each demo's name in the embedding file (provenance)

    def __post_init__(self) -> None:
        if (self.visual.shape != self.text.shape or self.visual.ndim != 2 or len(self.tasks) != self.visual.shape[0]
                or (self.demos and len(self.demos) != len(self.tasks))):
            raise InputError(f"a goal bank needs visual and text rows of one shape (M, D) and M tasks; got "
                             f"{tuple(self.visual.shape)}, {tuple(self.text.shape)} and {len(self.tasks)} tasks")

    @classmethod
    def from_rows(cls, embeddings: EmbeddingSet, rows: list[tuple[int, int]]) -> GoalBank:
        """The bank of demos whose (visual goal row, instruction row) in ``embeddings`` are ``rows``."""
        goal_rows = torch.tensor([g for g, _ in rows], dtype=torch.long)
        text_rows = torch.tensor([t for _, t in rows], dtype=torch.long)
        tasks = [embeddings.task_names[int(t)] for t in embeddings.visual_task[goal_rows]]
        demos = [embeddings.visual_episode[int(g)] for g in goal_rows] if embeddings.visual_episode else []
        return cls(embeddings.visual[goal_rows].float(), embeddings.text[text_rows].float(), tasks, demos)

    def save(self, folder: str | Path) -> Path:
        return write_tagged(Path(folder) / BANK_FILE, {"visual": self.visual, "text": self.text}, FORMAT_KEY,
                            {"format_version": FORMAT_VERSION, "tasks": self.tasks, "demos": self.demos})

    @classmethod
    def load(cls, folder: str | Path) -> GoalBank:
        tensors, meta = read_tagged(Path(folder) / BANK_FILE, FORMAT_KEY, FORMAT_VERSION, ("visual", "text"),
                                    "goal bank", f"`robomutual goal-bank --policy={folder}` (from the training "
                                    "data the checkpoint records)")
        return cls(tensors["visual"], tensors["text"], list(meta["tasks"]), list(meta.get("demos", [])))


class PromptProjector:
    """Maps a reduced goal vector of the modality a policy was not trained on into its training goals."""

    def __init__(self, model: torch.nn.Module, bank: GoalBank, config: ProjectionConfig) -> None:
        trained = model.cfg.train_modality
        if trained not in ("visual", "text"):
            raise InputError(f"a policy trained on {trained!r} goals has no other modality to project: use "
                             "--projection.mode=none")
        if config.mode == "none":
            raise InputError("PromptProjector needs projection mode bank or paired")
        self.trained, self.config = trained, config
        device = next(model.parameters()).device
        with torch.no_grad():
            self.values = model.goal_vectors(getattr(bank, trained).to(device), trained)
            other = "text" if trained == "visual" else "visual"
            self.keys = (self.values if config.mode == "bank"
                         else model.goal_vectors(getattr(bank, other).to(device), other))

    def __call__(self, goal: torch.Tensor, modality: str) -> torch.Tensor:
        """``goal`` (N, D') reduced unit vectors of ``modality``; those of the training modality are returned as
        they are."""
        if modality == self.trained:
            return goal
        return memory_projection(goal, self.keys, self.values, self.config.temperature)
