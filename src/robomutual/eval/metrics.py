"""Success rates with 95% Wilson intervals, per task and over a suite."""

from __future__ import annotations

import math
from collections.abc import Iterable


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
