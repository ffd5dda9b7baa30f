"""Paired bootstrap of success-rate statistics: estimates, interval widths, pairing, and the kept fraction."""

from __future__ import annotations

import numpy as np
import pytest

from robomutual.eval.metrics import kept_fraction, paired_bootstrap


def _outcomes(flags_by_task: dict[str, list[bool]]) -> dict[tuple[str, int], bool]:
    return {(task, ep): bool(f) for task, flags in flags_by_task.items() for ep, f in enumerate(flags)}


def _random(rate: float, n: int, seed: int) -> list[bool]:
    return list(np.random.default_rng(seed).random(n) < rate)


def test_difference_matches_the_paired_normal_interval():
    """For a large paired sample the bootstrap interval of a - b matches mean(d) +- 1.96 sd(d) / sqrt(n)."""
    a = _outcomes({"t": _random(0.7, 2000, 1)})
    b = _outcomes({"t": _random(0.4, 2000, 2)})
    est, low, high = paired_bootstrap({"a": a, "b": b}, lambda r: r["a"] - r["b"], resamples=2000, seed=0)
    d = 100.0 * (np.array(list(a.values()), float) - np.array(list(b.values()), float))
    assert est == pytest.approx(d.mean())
    half = 1.96 * d.std(ddof=1) / np.sqrt(len(d))
    assert low == pytest.approx(d.mean() - half, abs=0.15 * half)
    assert high == pytest.approx(d.mean() + half, abs=0.15 * half)


def test_pairing_removes_the_shared_noise():
    """Two conditions that agree on every episode but one: their difference's interval is under 2 points wide
    (the one differing episode drawn 0-3 times), where independent samples of two 50% rates at n = 400 would give
    about +-6.9 points."""
    base = _random(0.5, 400, 3)
    other = list(base)
    other[0] = not other[0]
    est, low, high = paired_bootstrap({"a": _outcomes({"t": base}), "b": _outcomes({"t": other})},
                                      lambda r: r["a"] - r["b"], seed=0)
    assert abs(est) == pytest.approx(100 / 400)
    assert 0 < high - low < 2.0
    assert paired_bootstrap({"a": _outcomes({"t": base})}, lambda r: r["a"], seed=4) == \
        paired_bootstrap({"a": _outcomes({"t": base})}, lambda r: r["a"], seed=4)  # a seed reproduces


def test_resampling_keeps_each_task_s_episode_count():
    """Within-task resampling: a task that always succeeds and one that never does give exactly 50% in every
    resample (an unstratified bootstrap would spread the rate)."""
    flags = _outcomes({"win": [True] * 30, "lose": [False] * 30})
    est, low, high = paired_bootstrap({"a": flags}, lambda r: r["a"], seed=0)
    assert (est, low, high) == (50.0, 50.0, 50.0)


def test_kept_fraction_formula_and_undefined_gain():
    stat = kept_fraction("cross", "same", "blind")
    assert stat({"cross": 60.0, "same": 80.0, "blind": 40.0}) == pytest.approx(0.5)
    assert np.isnan(stat({"cross": 60.0, "same": 40.0, "blind": 40.0}))
    same = _outcomes({"t": [True] * 10 + [False] * 10})
    est, low, high = paired_bootstrap({"cross": same, "same": same, "blind": same}, stat, seed=0)
    assert np.isnan(est) and np.isnan(low) and np.isnan(high)  # no gain over blind: nothing to keep


def test_conditions_must_share_episodes():
    with pytest.raises(ValueError, match="same"):
        paired_bootstrap({"a": _outcomes({"t": [True]}), "b": _outcomes({"u": [True]})}, lambda r: r["a"])
