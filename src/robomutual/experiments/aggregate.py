"""Aggregation of cell results over seeds, and the orderings the paper reports, checked on them."""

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


# (better method, its condition) should beat (worse method, its condition): the paper's reported ordering in
# cross-modal evaluation. GPT4-Synthetic trains on captions (text) and is evaluated with the real text, which
# the paper compares with Robo-MUTUAL trained on visual goals and evaluated with text.
PAPER_ORDERINGS = (
    (("robomutual", "visual", "text"), ("no_collapse", "visual", "text")),
    (("robomutual", "text", "visual"), ("no_collapse", "text", "visual")),
    (("robomutual", "visual", "text"), ("narrow", "visual", "text")),
    (("robomutual", "text", "visual"), ("narrow", "text", "visual")),
    (("robomutual", "visual", "text"), ("synthetic", "text", "text")),
)


def check_orderings(aggregates: dict[tuple[str, str, str, str], Aggregate]) -> list[dict]:
    """Each paper ordering whose two sides were measured: the difference of means and whether it holds.

    ``clear`` says whether the difference exceeds the two spreads combined (sqrt(std_a^2 + std_b^2)); with
    few seeds and episodes, a difference inside that is noise.
    """
    checks = []
    suites = sorted({k[0] for k in aggregates})
    for suite in suites:
        for (ma, ta, ea), (mb, tb, eb) in PAPER_ORDERINGS:
            a, b = aggregates.get((suite, ma, ta, ea)), aggregates.get((suite, mb, tb, eb))
            if a is None or b is None:
                continue
            diff = a.mean - b.mean
            spread = math.sqrt(a.std ** 2 + b.std ** 2)
            checks.append({"suite": suite, "better": f"{ma} ({ta}->{ea})", "worse": f"{mb} ({tb}->{eb})",
                           "better_mean": a.mean, "worse_mean": b.mean, "difference": diff,
                           "holds": diff > 0, "clear": abs(diff) > spread, "spread": spread})
    return checks
