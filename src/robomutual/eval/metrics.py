"""Success rates with 95% Wilson intervals, per task and over a suite."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import numpy as np


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (well behaved at 0% and 100%, unlike the normal one)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # the exact interval always contains p; in floats, center + half at p = 1 can land one ulp below 1 (n = 6:
    # 0.9999999999999999), so the bounds are clamped to contain the estimate, which error bars rely on
    return (max(0.0, min(p, center - half)), min(1.0, max(p, center + half)))


def summarize(flags: Iterable[bool]) -> dict[str, float]:
    flags = [bool(f) for f in flags]
    n, k = len(flags), sum(flags)
    low, high = wilson_interval(k, n)
    return {"n": n, "successes": k, "pc_success": 100.0 * k / n if n else float("nan"),
            "ci95_low": 100.0 * low, "ci95_high": 100.0 * high}


Outcomes = dict[tuple[str, int], bool]  # (task, episode) -> success


def paired_bootstrap(conditions: dict[str, Outcomes], statistic: Callable[[dict[str, float]], float],
                     resamples: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """``statistic`` of the conditions' success rates (in %), with a 95% percentile bootstrap interval.

    The conditions must share their (task, episode) keys: evaluation episodes of one seed start from the same
    initial state whatever the prompt, so episodes are resampled jointly (paired), within each task (the suite's
    task mix stays fixed). Resamples where the statistic is undefined (a zero denominator) are dropped; the
    interval is NaN when more than 5% of them are.
    """
    keys = sorted(next(iter(conditions.values())))
    if any(sorted(outcomes) != keys for outcomes in conditions.values()):
        raise ValueError("paired_bootstrap needs the same (task, episode) keys in every condition")
    names = list(conditions)
    table = np.array([[conditions[c][k] for c in names] for k in keys], dtype=float)  # (episodes, conditions)
    by_task: dict[str, list[int]] = {}
    for row, (task, _) in enumerate(keys):
        by_task.setdefault(task, []).append(row)

    def value(rows: np.ndarray) -> float:
        rates = 100.0 * table[rows].mean(0)
        return statistic(dict(zip(names, rates.tolist(), strict=True)))

    with np.errstate(divide="ignore", invalid="ignore"):
        estimate = value(np.arange(len(keys)))
    if not np.isfinite(estimate):
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    draws = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(resamples):
            rows = np.concatenate([rng.choice(r, size=len(r)) for r in by_task.values()])
            draws.append(value(rows))
    draws = np.array(draws)
    finite = draws[np.isfinite(draws)]
    if len(finite) < 0.95 * resamples:
        return estimate, float("nan"), float("nan")
    return estimate, float(np.percentile(finite, 2.5)), float(np.percentile(finite, 97.5))


def kept_fraction(cross: str, same: str, blind: str) -> Callable[[dict[str, float]], float]:
    """(cross - blind) / (same - blind): the share of what the prompt buys over no prompt that survives a change
    of prompt (modality or wording); a ratio of rates would flatter a policy that ignores its prompt."""
    def statistic(rates: dict[str, float]) -> float:
        gain = rates[same] - rates[blind]
        return (rates[cross] - rates[blind]) / gain if gain != 0 else float("nan")
    return statistic
