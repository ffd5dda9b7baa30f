"""Which prompt each evaluated episode gets.

- text: the task's canonical instruction, a held-out paraphrase (``TaskSpec.eval_paraphrases``: never in any
  training data, chosen per episode), or a user's JSON file mapping task names to lists of instructions.
- visual: the first and last agent-view frame of a HELD-OUT demo of the task (a demo from a separate prompt
  dataset, generated with another seed, so never the evaluated episode's own initial state).
- controls: ``wrong`` gives each episode the prompt of another task of the same family; ``blind`` no prompt (the policy's learned null goal;
  a zero goal for a policy trained without goal dropout).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robomutual.data.episodes import EpisodeRef, demo_for, demo_name, index_episodes
from robomutual.data.keys import DEFAULT_KEYS, DataKeys
from robomutual.envs.tasks import TaskSpec
from robomutual.errors import InputError

PROMPT_KINDS = ("visual", "text", "paraphrase", "custom_text")
CONTROLS = ("matched", "wrong", "blind")


@dataclass(frozen=True)
class PromptSpec:
    """A prompt, described so that a worker process can rebuild it: kind + text or (file, demo)."""

    kind: str  # visual | text | blind
    text: str | None = None
    demo_path: str | None = None
    demo: str | None = None
    demo_seed: int | None = None
    source_task: str | None = None  # the task the prompt describes (differs from the episode's for `wrong`)
    keys: DataKeys = DEFAULT_KEYS  # how the prompt demo's file is read (the keys the policy was trained with)

    def describe(self) -> str:
        if self.kind == "text":
            return self.text or ""
        if self.kind == "visual":
            return demo_name(self.demo_path, self.demo)
        return "zero goal"


def load_custom_texts(path: str | Path) -> dict[str, list[str]]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"instruction file {path} does not exist")
    data = json.loads(path.read_text())
    if not isinstance(data, dict) or not all(isinstance(v, list) and v and all(isinstance(t, str) for t in v)
                                             for v in data.values()):
        raise InputError(f"{path} must map task names to non-empty lists of instructions, e.g. "
                         '{"drawer-open": ["pull the drawer out"]}')
    return data


class PromptBank:
    """Prompts of every task of a suite for one prompt kind."""

    def __init__(self, tasks: list[TaskSpec], kind: str, prompt_dataset: str | Path | None = None,
                 custom_texts: dict[str, list[str]] | None = None, keys: DataKeys = DEFAULT_KEYS) -> None:
        if kind not in PROMPT_KINDS:
            raise InputError(f"prompt={kind!r} is not one of {PROMPT_KINDS}")
        self.kind, self.tasks = kind, {t.name: t for t in tasks}
        self.visual: dict[str, list] = {}
        self.keys = keys
        if kind == "visual":
            if prompt_dataset is None:
                raise InputError("visual prompts need --prompt_dataset: held-out demos of the suite "
                                 "(`robomutual demos --seed=<other seed> --out=...`)")
            self.visual = demos_by_task(index_episodes(prompt_dataset, keys), tasks)
            missing = sorted(set(self.tasks) - set(self.visual))
            if missing:
                raise InputError(f"{prompt_dataset} has no demos of the tasks {missing} (a demo counts for a task when "
                                 "its task name or its instruction is the task's)")
        if kind == "custom_text":
            if custom_texts is None:
                raise InputError("prompt=custom_text needs --instructions=<json file>")
            missing = sorted(set(self.tasks) - set(custom_texts))
            if missing:
                raise InputError(f"the instruction file has no entries for the tasks {missing}")
        if kind == "paraphrase":
            bare = sorted(t.name for t in tasks if not t.eval_paraphrases)
            if bare:
                raise InputError(f"prompt=paraphrase: the tasks {bare} have no held-out paraphrases; use "
                                 "prompt=custom_text --instructions=<json file> to give them unseen instructions")
        self.custom = custom_texts or {}

    def prompt(self, task: str, episode: int, rng: np.random.Generator) -> PromptSpec:
        spec = self.tasks[task]
        if self.kind == "text":
            return PromptSpec("text", text=spec.instruction, source_task=task)
        if self.kind == "paraphrase":
            # only the held-out ones: a training paraphrase would test recall, not generalisation to new words
            held_out = spec.eval_paraphrases
            return PromptSpec("text", text=held_out[episode % len(held_out)], source_task=task)
        if self.kind == "custom_text":
            options = self.custom[task]
            return PromptSpec("text", text=options[episode % len(options)], source_task=task)
        refs = self.visual[task]
        ref = refs[int(rng.integers(len(refs)))]
        return PromptSpec("visual", demo_path=ref.path, demo=ref.demo, source_task=task,
                          demo_seed=demo_for(ref).seed, keys=self.keys)


def _normal_text(text: str) -> str:
    return " ".join(text.lower().replace(".", " ").split())


def demos_by_task(refs: list[EpisodeRef], tasks: list[TaskSpec]) -> dict[str, list[EpisodeRef]]:
    """Each task's demos: those whose task name is the task's, or else whose instruction is the task's instruction
    (LeRobot conversions of LIBERO name an episode's task by its instruction, LIBERO's suites by its file name)."""
    by_name: dict[str, list[EpisodeRef]] = {}
    by_text: dict[str, list[EpisodeRef]] = {}
    for ref in refs:
        by_name.setdefault(ref.task, []).append(ref)
        by_text.setdefault(_normal_text(ref.instruction), []).append(ref)
    shared: dict[str, list[str]] = {}
    for spec in tasks:
        shared.setdefault(_normal_text(spec.instruction), []).append(spec.name)
    out = {}
    for spec in tasks:
        found = by_name.get(spec.name)
        if not found and by_text.get(_normal_text(spec.instruction)):
            namesakes = shared[_normal_text(spec.instruction)]
            if len(namesakes) > 1:  # tasks of different scenes with one instruction: its demos could be either's
                raise InputError(f"the prompt demos name no task {spec.name!r}, and its instruction "
                                 f"{spec.instruction!r} is also the instruction of {[n for n in namesakes if n != spec.name]}"
                                 " (libero_90 has such tasks in several scenes): demos that name their task by its "
                                 "instruction (LeRobot conversions) cannot tell them apart; use demos named by task "
                                 "(LIBERO's HDF5 files), or --tasks without the namesakes")
            found = by_text[_normal_text(spec.instruction)]
        if found:
            out[spec.name] = found
    return out


def other_task_in_family(task: TaskSpec, tasks: list[TaskSpec], episode: int) -> str:
    """A different task of the same family (the `wrong` control); families of one task have no wrong prompt."""
    others = [t.name for t in tasks if t.family == task.family and t.name != task.name]
    if not others:
        raise InputError(f"task {task.name!r} has no other task in its family {task.family!r}: no `wrong` prompt")
    return others[episode % len(others)]


def visual_prompt_frames(prompt: PromptSpec) -> tuple[np.ndarray, np.ndarray]:
    # the demo from the index the prompt bank built in this process (re-indexing the dataset per prompt would reopen
    # it and drop its decoded frames)
    return demo_for(EpisodeRef(prompt.demo_path, prompt.demo, 0, "", "", "", prompt.keys)).endpoints()
