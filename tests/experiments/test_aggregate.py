"""Aggregation over seeds and the paper-ordering checks, on hand-made cell results."""

from __future__ import annotations

import numpy as np
import pytest

from robomutual.experiments.aggregate import aggregate


def _r(method, train, ev, seed, pc, suite="ambiguous"):
    return {"suite": suite, "method": method, "train": train, "eval": ev, "seed": seed, "pc_success": pc}


def test_mean_and_sample_std_over_seeds_match_numpy():
    values = [10.0, 35.0, 60.0]
    results = [_r("robomutual", "visual", "text", s, v) for s, v in zip([2, 0, 1], values, strict=True)]
    results.append(_r("robomutual", "visual", "visual", 0, 80.0))
    aggs = aggregate(results)
    a = aggs[("ambiguous", "robomutual", "visual", "text")]
    assert a.seeds == (0, 1, 2) and a.values == (35.0, 60.0, 10.0)
    assert a.mean == pytest.approx(np.mean(values))
    assert a.std == pytest.approx(np.std(values, ddof=1))
    single = aggs[("ambiguous", "robomutual", "visual", "visual")]
    assert single.n == 1 and single.std == 0.0 and single.mean == 80.0


def test_a_seed_reported_twice_is_an_error():
    with pytest.raises(ValueError, match="seed 0"):
        aggregate([_r("robomutual", "visual", "text", 0, 1.0), _r("robomutual", "visual", "text", 0, 2.0)])
