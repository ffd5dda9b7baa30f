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
    # (M,) a partially labelled policy's demos whose training goal was their instruction (empty otherwise)
    labelled: list[bool] = field(default_factory=list)

    def __post_init__(self) -> None:
        if (self.visual.shape != self.text.shape or self.visual.ndim != 2 or len(self.tasks) != self.visual.shape[0]
                or (self.demos and len(self.demos) != len(self.tasks))
                or (self.labelled and len(self.labelled) != len(self.tasks))):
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
                             "temperatures": self.temperatures, "labelled": self.labelled})

    @classmethod
    def load(cls, folder: str | Path) -> GoalBank:
        tensors, meta = read_tagged(Path(folder) / BANK_FILE, FORMAT_KEY, FORMAT_VERSION, ("visual", "text"),
                                    "goal bank", f"`robomutual goal-bank --policy={folder}` (from the training "
                                    "data the checkpoint records)")
        return cls(tensors["visual"], tensors["text"], list(meta["tasks"]), list(meta.get("demos", [])),
                   {k: float(v) for k, v in meta.get("temperatures", {}).items()},
                   [bool(v) for v in meta.get("labelled", [])])

    def with_temperatures(self, model: torch.nn.Module) -> GoalBank:
        """This bank with the temperatures ``choose_temperature`` picks for ``model`` in each projection mode (none for
        a policy trained on both modalities, a single task, or a partially labelled one without a labelled demo)."""
        if model.cfg.train_modality not in ("visual", "text", "labelled") or len(set(self.tasks)) < 2 or (
                model.cfg.train_modality == "labelled" and not any(self.labelled)):
            return self  # nothing to project into (both), no other task to take a margin over, or no demo to choose on
        chosen = {mode: choose_temperature(model, self, mode) for mode in ("bank", "paired")}
        return GoalBank(self.visual, self.text, self.tasks, self.demos, chosen, self.labelled)


# the temperatures choose_temperature tries: the range where the softmax goes from one training goal to the mean
TEMPERATURE_GRID = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1)
MARGIN_TIE = 1e-6  # mean margins closer than this are a tie (float32 noise is about 1e-7)


def trained_on_text(model: torch.nn.Module, bank: GoalBank) -> torch.Tensor:
    """(M,) bool: which demos' training goal was their instruction (all or none, or the labelled demos of a
    partially labelled policy)."""
    trained, m = model.cfg.train_modality, len(bank.tasks)
    if trained == "labelled":
        if len(bank.labelled) != m:
            raise InputError("the goal bank of a partially labelled policy records no labelled demos: retrain it")
        return torch.tensor(bank.labelled, dtype=torch.bool)
    if trained not in ("visual", "text"):
        raise InputError(f"a policy trained on {trained!r} goals has no other modality to project: use "
                         "--projection.mode=none")
    return torch.full((m,), trained == "text", dtype=torch.bool)


@torch.no_grad()
def goal_vectors_of(model: torch.nn.Module, embeddings: torch.Tensor, modality: str | torch.Tensor) -> torch.Tensor:
    """``model``'s goal vectors of raw embeddings as it acts on them (no training-time corruption noise)."""
    device = next(model.parameters()).device
    was_training = model.reducer.training
    model.reducer.eval()
    try:
        return model.goal_vectors(embeddings.to(device),
                                  modality.to(device) if isinstance(modality, torch.Tensor) else modality)
    finally:
        model.reducer.train(was_training)


@torch.no_grad()
def projection_memory(model: torch.nn.Module, bank: GoalBank, mode: str, prompt: str
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(keys, values, rows) a prompt of modality ``prompt`` is projected with: values the training goal vectors of
    the demos ``rows`` (each in the modality it trained on), keys those (bank) or the same demos' ``prompt``
    modality (paired). Every demo is a row, but for a partially labelled policy's text prompts in paired mode only
    the labelled demos (the others' instructions never reached the policy)."""
    text_goal = trained_on_text(model, bank)
    rows = torch.arange(len(bank.tasks))
    if mode == "paired" and prompt == "text" and model.cfg.train_modality == "labelled":
        rows = torch.nonzero(text_goal).flatten()
    goals = torch.where(text_goal[rows, None], bank.text[rows], bank.visual[rows])
    values = goal_vectors_of(model, goals, text_goal[rows])
    keys = values if mode == "bank" else goal_vectors_of(model, getattr(bank, prompt)[rows], prompt)
    return keys, values, rows


def rule_queries(model: torch.nn.Module, bank: GoalBank) -> tuple[str, torch.Tensor]:
    """(modality, demo rows) choose_temperature projects: each demo's embedding in the modality it did NOT train on
    (instructions of a visual-trained policy, visual goals of a text-trained one, the visual goals of a partially
    labelled policy's labelled demos)."""
    trained = model.cfg.train_modality
    if trained == "labelled":
        return "visual", torch.nonzero(trained_on_text(model, bank)).flatten()
    return ("text" if trained == "visual" else "visual"), torch.arange(len(bank.tasks))


# queries scored at once by choose_temperature (its logits: this many x the training demos)
RULE_CHUNK = 1024


def choose_temperature(model: torch.nn.Module, bank: GoalBank, mode: str,
                       grid: tuple[float, ...] = TEMPERATURE_GRID) -> float:
    """The projection temperature, from the policy's training demos alone (``--projection.temperature=auto``): the
    grid's temperature with the highest mean margin (``temperature_margins``), the smallest of those within
    MARGIN_TIE of it."""
    scores = temperature_margins(model, bank, mode, grid)
    return next(t for t, score in zip(grid, scores, strict=True) if score >= max(scores) - MARGIN_TIE)


@torch.no_grad()
def temperature_margins(model: torch.nn.Module, bank: GoalBank, mode: str,
                        grid: tuple[float, ...] = TEMPERATURE_GRID) -> list[float]:
    """The mean leave-one-demo-out margin of each of ``grid``'s temperatures, from the training demos alone.

    Leave one demo out: each training demo's embedding in the modality the policy did not train it on
    (``rule_queries``) is projected into the other demos' training goals (``mode``'s memory without the demo's own
    row, which paired mode would otherwise find exactly), and scored by its margin over the nearest other task: its
    cosine with its own task's mean training goal (without the demo's own) minus the largest cosine with another
    task's. No evaluation prompt or rollout enters."""
    if mode not in ("bank", "paired"):
        raise InputError(f"choose_temperature needs projection mode bank or paired, got {mode!r}")
    prompt, query_rows = rule_queries(model, bank)
    keys, values, rows = projection_memory(model, bank, mode, prompt)
    names = sorted(set(bank.tasks))
    if len(names) < 2 or len(query_rows) == 0:
        raise InputError("choosing a projection temperature needs training demos of at least 2 tasks (a margin over "
                         "another task) and a demo to project; pass --projection.temperature=<number>")
    device = values.device
    task_of = torch.tensor([names.index(t) for t in bank.tasks], device=device)
    memory_task, query_task = task_of[rows.to(device)], task_of[query_rows.to(device)]
    sums = torch.nn.functional.one_hot(memory_task, len(names)).to(values.dtype).T @ values  # (tasks, D)
    prototypes = torch.nn.functional.normalize(sums, dim=-1)
    queries = goal_vectors_of(model, getattr(bank, prompt)[query_rows], prompt)
    margins: list[list[torch.Tensor]] = [[] for _ in grid]
    # queries in chunks: the logits are (queries x memory), which for tens of thousands of demos would not fit at once
    for start in range(0, len(query_rows), RULE_CHUNK):
        chunk = slice(start, start + RULE_CHUNK)
        own = (query_rows[chunk, None] == rows[None]).to(device)  # leave the demo itself out: of the memory and of
        own_prototype = torch.nn.functional.normalize(  # its own task's mean
            sums[query_task[chunk]] - own.to(values.dtype) @ values, dim=-1)
        other_task = torch.nn.functional.one_hot(query_task[chunk], len(names)).bool()
        for i, temperature in enumerate(grid):
            logits = (queries[chunk] @ keys.T / temperature).masked_fill(own, -float("inf"))
            projected = torch.nn.functional.normalize(torch.softmax(logits, -1) @ values, dim=-1)
            own_cos = (projected * own_prototype).sum(-1)
            other_cos = (projected @ prototypes.T).masked_fill(other_task, -float("inf")).amax(1)
            margins[i].append(own_cos - other_cos)
    return [float(torch.cat(m).mean()) for m in margins]


class PromptProjector:
    """Maps a reduced goal vector of the modality a policy was not trained on into its training goals (both
    modalities for a partially labelled policy, whose training goals mix them)."""

    def __init__(self, model: torch.nn.Module, bank: GoalBank, config: ProjectionConfig) -> None:
        trained_on_text(model, bank)  # refuses a policy with nothing to project into
        if config.mode == "none":
            raise InputError("PromptProjector needs projection mode bank or paired")
        self.trained, self.config = model.cfg.train_modality, config
        projected = ("visual", "text") if self.trained == "labelled" else \
            ("text" if self.trained == "visual" else "visual",)
        self.memory = {m: projection_memory(model, bank, config.mode, m)[:2] for m in projected}
        if config.temperature != "auto":
            self.temperature = float(config.temperature)
        elif config.mode in bank.temperatures:  # chosen when the policy was trained, on its training demos
            self.temperature = bank.temperatures[config.mode]
        else:  # a checkpoint saved before the rule: the same rule on the same training demos, now
            self.temperature = choose_temperature(model, bank, config.mode)

    def __call__(self, goal: torch.Tensor, modality: str) -> torch.Tensor:
        """``goal`` (N, D') reduced unit vectors of ``modality``; those of the training modality are returned as
        they are."""
        if modality not in self.memory:
            return goal
        keys, values = self.memory[modality]
        return memory_projection(goal, keys, values, self.temperature)
