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
    # projection mode -> the temperature choose_temperature picked for it when the policy was trained
    temperatures: dict[str, float] = field(default_factory=dict)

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
                            {"format_version": FORMAT_VERSION, "tasks": self.tasks, "demos": self.demos,
                             "temperatures": self.temperatures})

    @classmethod
    def load(cls, folder: str | Path) -> GoalBank:
        tensors, meta = read_tagged(Path(folder) / BANK_FILE, FORMAT_KEY, FORMAT_VERSION, ("visual", "text"),
                                    "goal bank", f"`robomutual goal-bank --policy={folder}` (from the training "
                                    "data the checkpoint records)")
        return cls(tensors["visual"], tensors["text"], list(meta["tasks"]), list(meta.get("demos", [])),
                   {k: float(v) for k, v in meta.get("temperatures", {}).items()})

    def with_temperatures(self, model: torch.nn.Module) -> GoalBank:
        """This bank with the temperatures ``choose_temperature`` picks for ``model`` in each projection mode its
        training modality allows (none for a policy trained on both)."""
        if model.cfg.train_modality not in ("visual", "text") or len(set(self.tasks)) < 2:
            return self  # nothing to project into (both), or no other task to take a margin over (one task)
        chosen = {mode: choose_temperature(model, self, mode) for mode in ("bank", "paired")}
        return GoalBank(self.visual, self.text, self.tasks, self.demos, chosen)


# the temperatures choose_temperature tries: the range where the softmax goes from one training goal to the mean
TEMPERATURE_GRID = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1)
MARGIN_TIE = 1e-6  # mean margins closer than this are a tie (float32 noise is about 1e-7)


@torch.no_grad()
def projection_memory(model: torch.nn.Module, bank: GoalBank, mode: str) -> tuple[torch.Tensor, torch.Tensor,
                                                                                  torch.Tensor]:
    """(queries, keys, values) of a projection into ``model``'s training goals: values the training demos' goal
    vectors in the trained modality, keys those (bank) or the same demos' other modality (paired), and queries
    the demos' other-modality goal vectors (what choose_temperature projects)."""
    trained = model.cfg.train_modality
    other = "text" if trained == "visual" else "visual"
    device = next(model.parameters()).device
    was_training = model.reducer.training
    model.reducer.eval()  # the goal vectors the policy acts on: no training-time corruption noise
    try:
        values = model.goal_vectors(getattr(bank, trained).to(device), trained)
        queries = model.goal_vectors(getattr(bank, other).to(device), other)
    finally:
        model.reducer.train(was_training)
    keys = values if mode == "bank" else queries
    return queries, keys, values


@torch.no_grad()
def choose_temperature(model: torch.nn.Module, bank: GoalBank, mode: str,
                       grid: tuple[float, ...] = TEMPERATURE_GRID) -> float:
    """The projection temperature, from the policy's training demos alone (``--projection.temperature=auto``).

    Leave one demo out: each training demo's embedding in the modality the policy was NOT trained on (its
    instruction for a visual-trained policy, its visual goal for a text-trained one) is projected into the other
    demos' training goals (``mode``'s keys and values without the demo's own row, which paired mode would
    otherwise find exactly), and scored by its margin over the nearest other task: its cosine with its own task's
    mean training goal (without the demo's own) minus the largest cosine with another task's. The grid's temperature with the highest mean
    margin is chosen (the smaller on a tie). No evaluation prompt or rollout enters."""
    if mode not in ("bank", "paired"):
        raise InputError(f"choose_temperature needs projection mode bank or paired, got {mode!r}")
    queries, keys, values = projection_memory(model, bank, mode)
    names = sorted(set(bank.tasks))
    if len(names) < 2:
        raise InputError("choosing a projection temperature needs training demos of at least 2 tasks (a margin over "
                         "another task); pass --projection.temperature=<number>")
    task = torch.tensor([names.index(t) for t in bank.tasks], device=values.device)
    one_hot = torch.nn.functional.one_hot(task, len(names)).to(values.dtype)  # (M, tasks)
    sums = one_hot.T @ values  # (tasks, D): each task's training goals summed
    # each demo's own task's mean without the demo itself (left out of the mean as of the memory), other tasks whole
    own_prototype = torch.nn.functional.normalize(sums[task] - values, dim=-1)
    prototypes = torch.nn.functional.normalize(sums, dim=-1)
    own = torch.eye(len(task), dtype=torch.bool, device=values.device)
    scores = []
    for temperature in grid:
        logits = (queries @ keys.T / temperature).masked_fill(own, -float("inf"))  # leave the demo itself out
        projected = torch.nn.functional.normalize(torch.softmax(logits, -1) @ values, dim=-1)
        own_cos = (projected * own_prototype).sum(-1)
        other_cos = (projected @ prototypes.T).masked_fill(one_hot.bool(), -float("inf")).amax(1)
        scores.append(float((own_cos - other_cos).mean()))
    # the smallest temperature within float noise of the best mean margin
    return next(t for t, score in zip(grid, scores, strict=True) if score >= max(scores) - MARGIN_TIE)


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
        _, self.keys, self.values = projection_memory(model, bank, config.mode)
        if config.temperature != "auto":
            self.temperature = float(config.temperature)
        elif config.mode in bank.temperatures:  # chosen when the policy was trained, on its training demos
            self.temperature = bank.temperatures[config.mode]
        else:  # a checkpoint saved before the rule: the same rule on the same training demos, now
            self.temperature = choose_temperature(model, bank, config.mode)

    def __call__(self, goal: torch.Tensor, modality: str) -> torch.Tensor:
        """``goal`` (N, D') reduced unit vectors of ``modality``; those of the training modality are returned as
        they are."""
        if modality == self.trained:
            return goal
        return memory_projection(goal, self.keys, self.values, self.temperature)
