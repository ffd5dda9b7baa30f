"""What a claim of the paper compares (``Claim``) and the episodes each side ran (``Episodes``): the data the claims'
tests (``experiments.claims``) and the design helper (``experiments.power``) both read."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Condition = tuple[str, str, str]  # (method, train, eval)
COMPARABLE_MARGIN = 10.0  # percentage points: "comparable performance" in the paper's figure 7 (a) and (c)


@dataclass(frozen=True)
class Claim:
    group: str  # "0" the prompt control, "1" transfer, "2" baselines, "3" ablations, "4" projection vs as it is
    text: str
    a: Condition
    b: Condition
    kind: str = "greater"  # greater: a > b | ratio: a >= factor * b | comparable: |a - b| <= margin |
    # kept: (a - c) >= factor * (b - c), the share of what b buys over the control c that a keeps
    factor: float = 1.0
    c: Condition | None = None  # kept: the blind control both a and b are measured against

    @property
    def needs_prompt_use(self) -> bool:
        """Whether a policy that ignores its prompt could pass it (then the blind control must fail first)."""
        return self.kind in ("ratio", "comparable", "kept")

    @property
    def gate(self) -> tuple[str, str]:
        """(train, eval modality) whose prompts must beat the blind control for this claim to count: side a's own
        (a cross-modal claim needs the cross-modal control; a paraphrase is a text prompt)."""
        train, ev = self.a[1], self.a[2]
        return train, "text" if ev == "paraphrase" else ev

    def weights(self) -> list[float]:
        """The claim's statistic as a weighted sum of its sides' success (a, b[, c]): positive where it holds."""
        if self.kind == "kept":
            return [1.0, -self.factor, self.factor - 1.0]
        return [1.0, -(self.factor if self.kind == "ratio" else 1.0)]


@dataclass
class Episodes:
    """One condition's outcomes: per seed, per task, the number of episodes and of successes; and, where known,
    each episode's outcome by its initial state (``outcomes[i][task][initial-state seed]``, for seed ``seeds[i]``)."""

    seeds: list[int]
    tasks: list[str]
    n: np.ndarray  # (seeds, tasks)
    successes: np.ndarray  # (seeds, tasks)
    outcomes: list[dict[str, dict[int, bool]]] | None = None

    @property
    def rate(self) -> np.ndarray:
        return self.successes / self.n

    @property
    def pc_success(self) -> float:
        return float(100 * self.rate.mean())

    @property
    def episodes(self) -> int:
        return int(self.n.sum())

    def seed_values(self) -> np.ndarray:
        """Each seed's success % (mean over tasks of per-task rates)."""
        return 100 * self.rate.mean(axis=1)

    def seed_variances(self, at_least: int = 0) -> np.ndarray:
        """The binomial variance of each seed's success % that its episodes alone give; a task's rate enters as
        (k + 1) / (n + 2) (a task at 0 or 100% has binomial noise too). ``at_least``: as if each (seed, task) with
        fewer episodes were re-evaluated at that many, its rate as it is."""
        p = (self.successes + 1) / (self.n + 2)
        return 1e4 * (p * (1 - p) / np.maximum(self.n, at_least)).sum(axis=1) / p.shape[1] ** 2


def shared_seeds(*sides: Episodes) -> list[int]:
    """The seeds every side evaluated, in the first side's order."""
    return [s for s in sides[0].seeds if all(s in e.seeds for e in sides)]


def shared_episodes(*sides: Episodes) -> tuple[Episodes, ...]:
    """The sides on the episodes all of them evaluated: their shared seeds and tasks, and per (seed, task) the initial
    states all ran. A task without a shared episode in some shared seed is left out for every seed (a seed's value
    is a mean over the same tasks on every side). Sides without episode identities pair on whole cells."""
    seeds = shared_seeds(*sides)
    tasks = [task for task in sides[0].tasks if all(task in e.tasks for e in sides)]
    if any(e.outcomes is None for e in sides):
        def cells(e: Episodes) -> Episodes:
            rows = np.ix_([e.seeds.index(s) for s in seeds], [e.tasks.index(x) for x in tasks])
            return Episodes(seeds, tasks, e.n[rows], e.successes[rows])

        return tuple(cells(e) for e in sides)
    outs = [{s: e.outcomes[e.seeds.index(s)] for s in seeds} for e in sides]
    common = {(s, task): sorted(set.intersection(*(set(o[s][task]) for o in outs))) for s in seeds for task in tasks}
    tasks = [task for task in tasks if all(common[s, task] for s in seeds)]
    if not tasks:
        raise ValueError(f"the sides share no episode (seeds {seeds}): they ran other initial states")

    def side(out: dict[int, dict[str, dict[int, bool]]]) -> Episodes:
        n = np.array([[len(common[s, task]) for task in tasks] for s in seeds], dtype=float)
        k = np.array([[sum(out[s][task][e] for e in common[s, task]) for task in tasks] for s in seeds], dtype=float)
        return Episodes(seeds, tasks, n, k, [{task: {e: out[s][task][e] for e in common[s, task]} for task in tasks}
                                             for s in seeds])

    return tuple(side(o) for o in outs)
