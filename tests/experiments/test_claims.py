"""Claims tested on episodes: the bootstrap against explicit resampling, verdicts, pairing, and the seed level."""

from __future__ import annotations

import json

import numpy as np
import pytest

from robomutual.experiments.claims import (
    FAILS,
    HOLDS,
    UNCLEAR,
    Claim,
    Episodes,
    bootstrap,
    check_claim,
    check_claims,
    collect,
    paper_claims,
)


def _episodes(rates_per_seed: list[list[float]], n: int = 20) -> Episodes:
    """Seeds x tasks success rates (multiples of 1/n) as episode counts."""
    rates = np.asarray(rates_per_seed, dtype=float)
    return Episodes(list(range(rates.shape[0])), [f"t{i}" for i in range(rates.shape[1])],
                    np.full(rates.shape, float(n)), np.round(rates * n))


def test_binomial_draws_match_resampling_seeds_then_episodes_explicitly():
    ep = _episodes([[0.9, 0.2], [0.5, 0.5], [0.7, 0.1]], n=10)
    fast = bootstrap(ep, reps=20_000, seed=1)[0]
    # the same hierarchical bootstrap written out: draw seeds, then each (seed, task)'s episodes
    rng = np.random.default_rng(2)
    outcomes = [[np.r_[np.ones(int(k)), np.zeros(int(n - k))] for n, k in zip(ns, ks, strict=True)]
                for ns, ks in zip(ep.n, ep.successes, strict=True)]
    slow = []
    for _ in range(4000):
        seeds = rng.integers(0, 3, 3)
        slow.append(100 * np.mean([[rng.choice(o, o.size).mean() for o in outcomes[s]] for s in seeds]))
    assert fast.mean() == pytest.approx(np.mean(slow), abs=0.5)
    assert fast.std() == pytest.approx(np.std(slow), rel=0.06)
    assert fast.mean() == pytest.approx(ep.pc_success, abs=0.3)


def test_verdicts_follow_the_interval():
    good, bad = _episodes([[0.9] * 2] * 3, n=50), _episodes([[0.4] * 2] * 3, n=50)
    greater = Claim("2", "a beats b", ("a", "v", "t"), ("b", "v", "t"))
    assert check_claim(greater, good, bad)["verdict"] == HOLDS
    assert check_claim(greater, bad, good)["verdict"] == FAILS
    few_a, few_b = _episodes([[0.6]], n=5), _episodes([[0.4]], n=5)
    result = check_claim(greater, few_a, few_b)
    assert result["verdict"] == UNCLEAR and result["ci95"][0] < 0 < result["ci95"][1]

    ratio = Claim("1", "a reaches 0.8 b", ("a", "v", "t"), ("b", "v", "v"), "ratio", 0.8)
    near, full = _episodes([[0.46] * 2] * 3, n=200), _episodes([[0.5] * 2] * 3, n=200)  # 0.92 x
    out = check_claim(ratio, near, full)
    assert out["statistic"] == pytest.approx(46 - 0.8 * 50) and out["verdict"] == HOLDS
    assert out["ratio"] == pytest.approx(0.92)
    assert check_claim(ratio, _episodes([[0.2] * 2] * 3, n=50), full)["verdict"] == FAILS  # 0.4 x

    comparable = Claim("3", "comparable", ("a", "v", "t"), ("b", "v", "t"), "comparable")
    assert check_claim(comparable, full, _episodes([[0.52] * 2] * 3, n=50))["verdict"] == HOLDS
    assert check_claim(comparable, good, bad)["verdict"] == FAILS  # 50 points apart
    assert check_claim(comparable, few_a, few_b)["verdict"] == UNCLEAR


def test_seeds_that_disagree_widen_the_interval_beyond_what_pooled_episodes_say():
    # a: two seeds perfect, one poor (73% over 300 episodes); b: 60% on every seed. Pooling the episodes, a two-
    # proportion test would call a better; the seeds' spread says it cannot tell.
    a = _episodes([[1.0], [1.0], [0.2]], n=100)
    b = _episodes([[0.6], [0.6], [0.6]], n=100)
    pooled_se = np.sqrt(0.733 * 0.267 / 300 + 0.6 * 0.4 / 300) * 100
    assert (a.pc_success - b.pc_success) / pooled_se > 3
    result = check_claim(Claim("2", "a beats b", ("a", "v", "t"), ("b", "v", "t")), a, b)
    assert result["verdict"] == UNCLEAR and result["ci95"][0] < 0


def test_sides_that_share_seeds_are_paired():
    # a is b plus 10 points on every seed, while seeds differ by 60 points: paired, the gap is clear
    b = _episodes([[0.2], [0.5], [0.8]], n=200)
    a = _episodes([[0.3], [0.6], [0.9]], n=200)
    paired = check_claim(Claim("2", "x", ("a", "v", "t"), ("b", "v", "t")), a, b)
    unpaired_b = Episodes([10, 11, 12], b.tasks, b.n, b.successes)  # other seeds: drawn independently
    unpaired = check_claim(Claim("2", "x", ("a", "v", "t"), ("b", "v", "t")), a, unpaired_b)
    assert paired["verdict"] == HOLDS and unpaired["verdict"] == UNCLEAR
    assert np.diff(paired["ci95"])[0] < np.diff(unpaired["ci95"])[0] / 3


def _cell(tmp_path, method, train, ev, seed, outcomes, protocol="success_any"):
    folder = tmp_path / f"{method}-{train}-{ev}-{seed}"
    folder.mkdir()
    episodes = [{"task": task, "episode": i, "success_any": bool(s), "success_last": not bool(s)}
                for task, values in outcomes.items() for i, s in enumerate(values)]
    (folder / "eval_info.json").write_text(json.dumps({"per_episode": episodes}))
    return {"suite": "ambiguous", "method": method, "train": train, "eval": ev, "seed": seed,
            "protocol": protocol, "eval_info": str(folder / "eval_info.json")}


def test_collect_counts_episodes_per_seed_and_task_under_the_cells_protocol(tmp_path):
    results = [_cell(tmp_path, "robomutual", "visual", "text", s, {"x": [1, 0, 1], "y": [0, 0, 1]}) for s in (0, 1)]
    results.append(_cell(tmp_path, "narrow", "visual", "text", 0, {"x": [1, 1, 1], "y": [1, 1, 1]}, "success_last"))
    eps = collect(results)
    ours = eps[("ambiguous", "robomutual", "visual", "text")]
    assert ours.seeds == [0, 1] and ours.tasks == ["x", "y"]
    assert ours.n.tolist() == [[3, 3], [3, 3]] and ours.successes.tolist() == [[2, 1], [2, 1]]
    assert ours.pc_success == pytest.approx(50.0)
    assert eps[("ambiguous", "narrow", "visual", "text")].pc_success == 0.0  # success_last is False everywhere
    claims = check_claims(results, reps=2000)
    assert [c["claim"] for c in claims] == ["beats the narrow encoder, trained on visual goals, prompted with text"]
    assert claims[0]["episodes"] == [12, 6] and claims[0]["seeds"] == [2, 1]


def test_paper_claims_cover_the_grids_ablation_methods():
    texts = [c.text for c in paper_claims({"robomutual", "gaussian_0.1", "gaussian_0.5", "alpha_0.5"})]
    assert "(b) cosine noise beats Gaussian noise std 0.1" in texts and "(c) alpha 0.2 and alpha 0.5 are comparable" in texts
    assert sum(t.startswith("transfers") for t in texts) == 2  # both directions
