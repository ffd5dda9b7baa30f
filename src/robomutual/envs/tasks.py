"""Tasks and suites of the built-in benchmark, read from the data files beside this module.

A ``TaskSpec`` says everything needed to build one task's environment and prompt it: the Meta-World
environment, the canonical instruction and its paraphrases, and how its initial state is drawn.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cache
from importlib import resources

from robomutual.envs.libero_suites import LIBERO_SUITES, PROTOCOLS, libero_task_list
from robomutual.errors import InputError

SUITES = ("ambiguous", "mt10", "mt50")
# The last EVAL_PARAPHRASES paraphrases of every task are held out: they are the "never seen" prompts of
# evaluation and reach nothing else (not the encoder corpus, the gap statistics, the embedding cache or any
# policy). The other paraphrases may be used in training (the corpus draws instructions from them).
EVAL_PARAPHRASES = 2  # built-in: scripted experts generate their demos
# LIBERO's suites (the `libero` extra): evaluation on users' datasets, tasks read from LIBERO's benchmark
ALL_SUITES = SUITES + LIBERO_SUITES


@dataclass(frozen=True)
class TaskSpec:
    """One task of one suite."""

    name: str  # Meta-World name without the version suffix, e.g. "faucet-open"
    suite: str
    instruction: str
    paraphrases: tuple[str, ...]
    family: str | None = None  # tasks of one family share a scene and an initial-state distribution
    reset_low: tuple[float, ...] | None = None  # None: the task's own Meta-World reset space
    reset_high: tuple[float, ...] | None = None
    hand_init_pos: tuple[float, ...] | None = None
    qpos: dict[int, float] = field(default_factory=dict)
    visible_sites: tuple[str, ...] = ()
    # sibling tasks whose success passes through this task's (the wrong control revokes this task's success
    # when the prompted sibling's is met, so that doing the sibling never scores)
    success_implied_by: tuple[str, ...] = ()
    max_steps: int = 300  # episode budget: enough for the scripted expert with margin

    @property
    def train_paraphrases(self) -> tuple[str, ...]:
        """Paraphrases that training data may use (the encoder corpus)."""
        return self.paraphrases[: max(0, len(self.paraphrases) - EVAL_PARAPHRASES)]

    @property
    def eval_paraphrases(self) -> tuple[str, ...]:
        """Held-out paraphrases: evaluation prompts only (an empty tuple for tasks without paraphrases)."""
        return self.paraphrases[max(0, len(self.paraphrases) - EVAL_PARAPHRASES):]

    @property
    def training_texts(self) -> tuple[str, ...]:
        """Every text of the task that training may see: the canonical instruction and the training paraphrases."""
        return (self.instruction, *self.train_paraphrases)

    @property
    def env_name(self) -> str:
        return f"{self.name}-v3"

    @property
    def key(self) -> str:
        return f"{self.suite}/{self.name}"


def _load(name: str) -> dict:
    return json.loads(resources.files("robomutual.envs").joinpath("data", name).read_text())


@cache
def instructions() -> dict[str, tuple[str, ...]]:
    """Task name -> (canonical instruction, paraphrase, ...)."""
    data = _load("instructions.json")
    data.pop("_about", None)
    return {k: tuple(v) for k, v in data.items()}


def training_paraphrases(task: str) -> tuple[str, ...]:
    """The built-in paraphrases of ``task`` that training may use (empty for a task without built-in texts)."""
    texts = instructions().get(task)
    return () if texts is None else texts[1:max(1, len(texts) - EVAL_PARAPHRASES)]


def all_task_names() -> list[str]:
    return sorted(instructions())


def _spec(name: str, suite: str, **kwargs: object) -> TaskSpec:
    texts = instructions()
    if name not in texts:
        raise InputError(f"no instructions for task {name!r}; known tasks: {', '.join(sorted(texts))}")
    budgets = _load("suites.json")["max_steps"]
    return TaskSpec(name=name, suite=suite, instruction=texts[name][0], paraphrases=texts[name][1:],
                    max_steps=int(budgets.get(name, budgets["_default"])), **kwargs)


@cache
def suite_tasks(suite: str) -> tuple[TaskSpec, ...]:
    """The tasks of ``suite`` in a fixed order."""
    data = _load("suites.json")
    markers = set(data["goal_marker_tasks"])
    if suite == "ambiguous":
        specs = []
        for family, fam in data["ambiguous"].items():
            for name in fam["tasks"]:
                specs.append(_spec(
                    name, suite, family=family, reset_low=tuple(fam["reset_low"]), reset_high=tuple(fam["reset_high"]),
                    hand_init_pos=tuple(fam["hand_init_pos"]), qpos={int(k): float(v) for k, v in fam["qpos"].items()},
                    visible_sites=tuple(fam["visible_sites"]),
                    success_implied_by=tuple(fam.get("success_implied_by", {}).get(name, ()))))
        return tuple(specs)
    if suite in LIBERO_SUITES:
        # one scene per LIBERO suite: the `wrong` control takes another task of the same suite
        return tuple(TaskSpec(name=name, suite=suite, instruction=text, paraphrases=(), family=suite,
                              max_steps=PROTOCOLS["official"].max_steps) for name, text in libero_task_list(suite))
    if suite == "mt10":
        names = data["mt10"]
    elif suite == "mt50":
        # Meta-World's 50 tasks less those whose scripted expert stays under 90% success (see suites.json).
        names = [n for n in all_task_names() if n not in data["excluded_from_mt50"]]
    else:
        raise InputError(f"unknown suite {suite!r}; choose one of {ALL_SUITES}")
    return tuple(_spec(n, suite, visible_sites=("goal",) if n in markers else ()) for n in names)


def get_task(suite: str, name: str) -> TaskSpec:
    for spec in suite_tasks(suite):
        if spec.name == name:
            return spec
    names = ", ".join(s.name for s in suite_tasks(suite))
    raise InputError(f"unknown task {name!r} in suite {suite!r}; its tasks are: {names}")


def families(suite: str) -> dict[str, list[TaskSpec]]:
    """Family name -> its tasks (suites without families give one family per task)."""
    out: dict[str, list[TaskSpec]] = {}
    for spec in suite_tasks(suite):
        out.setdefault(spec.family or spec.name, []).append(spec)
    return out
