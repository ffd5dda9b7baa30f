"""Aggregation of cell results over seeds (the paper's claims are tested on episodes: ``claims``)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Aggregate:
    suite: str
    method: str
    train: str
    eval: str
    seeds: tuple[int, ...]
    values: tuple[float, ...]  # pc_success of each seed, in the order of `seeds`

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def mean(self) -> float:
        return sum(self.values) / self.n

    @property
    def std(self) -> float:
        """Sample standard deviation over seeds (0 for a single seed)."""
        if self.n < 2:
            return 0.0
        m = self.mean
        return math.sqrt(sum((v - m) ** 2 for v in self.values) / (self.n - 1))

    @property
    def condition(self) -> str:
        return f"{self.train}->{self.eval}"

    def to_dict(self) -> dict:
        return {"suite": self.suite, "method": self.method, "train": self.train, "eval": self.eval,
                "seeds": list(self.seeds), "values": list(self.values), "n": self.n, "mean": self.mean,
                "std": self.std}


def aggregate(results: list[dict]) -> dict[tuple[str, str, str, str], Aggregate]:
    """Group cell results by (suite, method, train, eval); one value per seed (a repeated seed is an error)."""
    groups: dict[tuple[str, str, str, str], dict[int, float]] = {}
    for r in results:
        key = (r["suite"], r["method"], r["train"], r["eval"])
        seeds = groups.setdefault(key, {})
        if int(r["seed"]) in seeds:
            raise ValueError(f"two results for {key} with seed {r['seed']}")
        seeds[int(r["seed"])] = float(r["pc_success"])
    out = {}
    for key, by_seed in sorted(groups.items()):
        seeds = tuple(sorted(by_seed))
        out[key] = Aggregate(*key, seeds, tuple(by_seed[s] for s in seeds))
    return out
