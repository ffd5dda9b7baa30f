"""The design helper: its power formula against simulated t-tests, and designs that grow as effects shrink."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import t as student_t

from robomutual.experiments.claim_data import Claim, Episodes
from robomutual.experiments.power import cheapest_design, power, seed_spread


@pytest.mark.parametrize("effect, sigma2, seeds", [(5.0, 10.0, 3), (3.0, 4.0, 5), (8.0, 30.0, 4)])
def test_power_matches_simulated_paired_t_tests(effect, sigma2, seeds):
    """Per-seed differences ~ N(effect, sigma2): the share of 95% t-tests that reject is the predicted power."""
    rng = np.random.default_rng(0)
    d = rng.normal(effect, np.sqrt(sigma2), (20000, seeds))
    t_stat = d.mean(1) / (d.std(1, ddof=1) / np.sqrt(seeds))
    rejected = float((np.abs(t_stat) > student_t.ppf(0.975, seeds - 1)).mean())
    assert power(effect, sigma2, 0.0, seeds) == pytest.approx(rejected, abs=0.015)


def _sides(rate_a: float, rate_b: float, seeds: int = 3, tasks: int = 10, n: int = 10) -> list[Episodes]:
    shape = (seeds, tasks)
    return [Episodes(list(range(seeds)), [f"t{i}" for i in range(tasks)], np.full(shape, float(n)),
                     np.full(shape, round(rate * n), dtype=float)) for rate in (rate_a, rate_b)]


def test_smaller_effects_need_bigger_designs_and_the_spread_is_beyond_binomial():
    claim = Claim("2", "a beats b", ("a", "v", "t"), ("b", "v", "t"))
    big = cheapest_design(claim, _sides(0.7, 0.4), 30.0, policies=2)
    small = cheapest_design(claim, _sides(0.55, 0.5), 5.0, policies=2)
    assert big is not None and small is not None and small.cost > big.cost and small.power >= 0.8
    assert cheapest_design(claim, _sides(0.5, 0.5), 0.0, policies=2) is None  # nothing to decide
    # identical seeds: no spread beyond the episodes' noise
    assert seed_spread(_sides(0.6, 0.4), np.array([1.0, -1.0])) == 0.0
    # comparable: the effect is the distance to the 10-point margin, so a difference of 9.5 is hard to decide
    comparable = Claim("3", "comparable", ("a", "v", "t"), ("b", "v", "t"), "comparable")
    near_margin = cheapest_design(comparable, _sides(0.58, 0.5, n=200), 8.0, policies=2)
    clear = cheapest_design(comparable, _sides(0.5, 0.5, n=200), 0.0, policies=2)
    assert clear is not None and near_margin is not None and near_margin.cost > clear.cost
    assert cheapest_design(comparable, _sides(0.595, 0.5, n=200), 9.5, policies=2) is None  # beyond 10 x 100


def test_designs_are_sized_for_the_claims_own_test_level():
    """A "comparable" claim is a TOST at 5% (one-sided tests, a 90% interval): its power uses t_0.95, not the
    two-sided t_0.975; and a design sized for a multiplicity-adjusted alpha needs more than one at 0.05."""
    from scipy.stats import nct

    assert power(6.0, 10.0, 5.0, 3, one_sided=True) == pytest.approx(
        nct.sf(student_t.ppf(0.95, 2), 2, 6.0 / np.sqrt(15.0 / 3)))
    assert power(6.0, 10.0, 5.0, 3) == pytest.approx(nct.sf(student_t.ppf(0.975, 2), 2, 6.0 / np.sqrt(15.0 / 3)))
    comparable = Claim("3", "comparable", ("a", "v", "t"), ("b", "v", "t"), "comparable")
    from robomutual.experiments.power import _binomial_variance

    sides, weights = _sides(0.5, 0.5, n=200), np.array([1.0, -1.0])
    design = cheapest_design(comparable, sides, 0.0, policies=2)
    assert design is not None and design.alpha == 0.05
    binomial = _binomial_variance(sides, weights, design.episodes_per_task)
    assert design.power == pytest.approx(power(10.0, 0.0, binomial, design.seeds, one_sided=True))
    assert design.power > power(10.0, 0.0, binomial, design.seeds)  # the two-sided test would have less
    claim = Claim("2", "a beats b", ("a", "v", "t"), ("b", "v", "t"))
    at_5 = cheapest_design(claim, _sides(0.6, 0.5), 10.0, policies=2)
    adjusted = cheapest_design(claim, _sides(0.6, 0.5), 10.0, policies=2, alpha=0.05 / 20)
    assert at_5 is not None and adjusted is not None and adjusted.cost > at_5.cost and "alpha 0.0025" in \
        adjusted.describe()


def test_the_minimum_detectable_effect_is_detected_at_80_percent():
    from robomutual.experiments.power import TARGET_POWER, _binomial_variance, minimum_detectable_effect

    claim = Claim("2", "a beats b", ("a", "v", "t"), ("b", "v", "t"))
    sides = _sides(0.6, 0.5)
    mde = minimum_detectable_effect(claim, sides)
    weights = np.array([1.0, -1.0])
    binomial = float(sum(w ** 2 * e.seed_variances() for w, e in zip(weights, sides, strict=True)).mean())
    assert power(mde, seed_spread(sides, weights), binomial, 3) == pytest.approx(TARGET_POWER, abs=1e-6)
    assert minimum_detectable_effect(claim, _sides(0.6, 0.5, n=100)) < mde  # more episodes detect less
    assert _binomial_variance(sides, weights, 10) > _binomial_variance(sides, weights, 100)


def test_adding_seeds_counts_the_grids_own_seeds_at_their_noise():
    """``extension_power``: with nothing added it is the grid's own design's power; with seeds added at more
    episodes, a t-test over seeds of unequal noise (simulated) rejects about as often as it predicts; and
    ``cheapest_extension`` is the fewest added seeds reaching 80% at its episodes (with the kept seeds as they are or
    re-evaluated), its cost theirs and the re-evaluation's, and nothing is cheaper."""
    from robomutual.experiments.power import (
        TRAIN_EPISODES,
        _binomial_variance,
        _grid_binomial_variance,
        cheapest_extension,
        extension_power,
    )

    claim = Claim("2", "a beats b", ("a", "v", "t"), ("b", "v", "t"))
    sides, weights = _sides(0.6, 0.5, seeds=3, n=10), np.array([1.0, -1.0])
    sigma2 = seed_spread(sides, weights)
    assert extension_power(sides, weights, 6.0, 0, 50, 0.05) == pytest.approx(
        power(6.0, sigma2, _grid_binomial_variance(sides, weights), 3))

    # seeds that differ beyond their episodes' noise (a's seeds at 50, 70 and 90%), so the seeds' spread counts too
    spread = [Episodes([0, 1, 2], [f"t{i}" for i in range(10)], np.full((3, 10), 10.0),
                       np.repeat(np.array([[5.0], [7.0], [9.0]]), 10, axis=1)), sides[1]]
    sigma2 = seed_spread(spread, weights)
    assert sigma2 > 100
    kept = sum(w ** 2 * e.seed_variances() for w, e in zip(weights, spread, strict=True))
    added, n, effect, alpha = 6, 50, 20.0, 0.02
    variances = np.concatenate([kept, np.full(added, _binomial_variance(spread, weights, n))]) + sigma2
    rng = np.random.default_rng(1)
    d = rng.normal(effect, np.sqrt(variances), (40000, variances.size))
    t_stat = d.mean(1) / (d.std(1, ddof=1) / np.sqrt(variances.size))
    rejected = float((np.abs(t_stat) > student_t.ppf(1 - alpha / 2, variances.size - 1)).mean())
    # near, not exact: a t-test over seeds of unequal noise may reject a little more often than t(S - 1) predicts;
    # leaving out the seeds' spread would predict far more (the kept seeds' own noise: the last assert)
    assert extension_power(spread, weights, effect, added, n, alpha) == pytest.approx(rejected, abs=0.06)
    assert power(effect, 0.0, float(variances.mean() - sigma2), variances.size, alpha) > rejected + 0.1

    ext = cheapest_extension(claim, sides, 6.0, policies=2, alpha=alpha)
    assert ext is not None and ext.power >= 0.8 and ext.seeds == 3 + ext.added_seeds and ext.added_seeds > 0
    r = ext.reevaluated_to
    assert extension_power(sides, weights, 6.0, ext.added_seeds - 1, ext.episodes_per_task, alpha, reevaluate=r) < 0.8
    extra = 3 * 2 * 10 * r if r > 10 else 0  # the kept 3 seeds x 2 sides run all 10 tasks again at r
    assert ext.cost == extra + ext.added_seeds * (2 * TRAIN_EPISODES + 2 * ext.episodes_per_task * 10)
    assert f"+{ext.added_seeds} seeds x {ext.episodes_per_task} episodes per task" in ext.describe()
    # nothing is cheaper: every (re-evaluation, added seeds, episodes) that reaches 80%, searched exhaustively
    for again in (0, 20, 30, 50, 100):
        cost_again = 3 * 2 * 10 * again
        for n in (10, 20, 30, 50, 100):
            for k in range(0 if again else 1, 11):
                if extension_power(sides, weights, 6.0, k, n, alpha, reevaluate=again) >= 0.8:
                    assert cost_again + k * (2 * TRAIN_EPISODES + 2 * n * 10) >= ext.cost
    assert cheapest_extension(claim, sides, 0.0, policies=2) is None  # nothing to decide
    # the kept seeds' noise stays in the test: the same added seeds give less power after noisier kept seeds
    noisy = _sides(0.6, 0.5, seeds=3, n=4)
    assert extension_power(noisy, weights, 6.0, 4, 50, alpha) < extension_power(sides, weights, 6.0, 4, 50, alpha)


def _episode_sides(rates: tuple[float, float], episodes: tuple[int, int], seeds: int = 8,
                   tasks: int = 10) -> list[Episodes]:
    """Sides with each episode's outcome by its initial state (0, 1, ...): the first ``episodes[i]`` of side i,
    success where ``index % 4 < 4 * rate`` (so any first 4k episodes have the side's rate)."""
    out = []
    for rate, m in zip(rates, episodes, strict=True):
        names = [f"t{i}" for i in range(tasks)]
        outcomes = [{t: {e: e % 4 < 4 * rate for e in range(m)} for t in names} for _ in range(seeds)]
        n = np.full((seeds, tasks), float(m))
        out.append(Episodes(list(range(seeds)), names, n, n * rate, outcomes))
    return out


def test_reevaluating_the_kept_policies_can_decide_without_training():
    """Many seeds at few episodes per task, no spread between them: their own noise is what hides the effect, so
    re-evaluating their kept policies at more episodes decides it for evaluation episodes alone, cheaper than any new
    seed. Its power is the t-test's with each seed's binomial variance at the raised episodes (each task's rate from
    its episodes as they are) plus the seeds' spread as the grid shows it, written out here."""
    from robomutual.experiments.power import TRAIN_EPISODES, cheapest_extension, extension_power

    claim = Claim("2", "a beats b", ("a", "v", "t"), ("b", "v", "t"))
    sides, weights = _sides(0.75, 0.5, seeds=8, n=4), np.array([1.0, -1.0])
    assert extension_power(sides, weights, 8.0, 0, 4, 0.01) < 0.8  # as they are, too noisy

    def per_seed(rates: list[float], m: int, r: int) -> float:  # both sides (weight +-1), 10 tasks, at r episodes
        return sum(1e4 * 10 * q * (1 - q) / r / 10 ** 2 for q in [(x * m + 1) / (m + 2) for x in rates])

    r = 20
    assert extension_power(sides, weights, 8.0, 0, r, 0.01, reevaluate=r) == pytest.approx(
        power(8.0, 0.0, per_seed([0.75, 0.5], 4, r), 8, 0.01))
    # seeds that differ: the spread is the grid's as it is (its values' variance beyond their 4 episodes' noise)
    a = np.repeat(np.array([[1.0], [2.0], [3.0], [4.0]] * 2), 10, axis=1)  # a's seeds at 25, 50, 75, 100%
    spread = [Episodes(list(range(8)), sides[0].tasks, np.full((8, 10), 4.0), a), sides[1]]
    values = 100 * a.mean(1) / 4 - 50
    variances = [per_seed([x, 0.5], 4, 4) for x in a[:, 0] / 4]
    sigma2 = values.var(ddof=1) - np.mean(variances)
    assert sigma2 > 0 and seed_spread(spread, weights) == pytest.approx(sigma2)
    assert extension_power(spread, weights, 8.0, 0, r, 0.01, reevaluate=r) == pytest.approx(
        power(8.0, sigma2, np.mean([per_seed([x, 0.5], 4, r) for x in a[:, 0] / 4]), 8, 0.01))

    ext = cheapest_extension(claim, sides, 8.0, policies=2, alpha=0.01)
    assert ext is not None and ext.added_seeds == 0 and ext.seeds == 8 and ext.power >= 0.8
    assert ext.cost == 8 * 2 * 10 * ext.reevaluated_to  # every cell runs all its tasks again
    new_seeds = [k * (2 * TRAIN_EPISODES + 2 * n * 10) for n in (10, 20, 30, 50, 100) for k in range(1, 11)
                 if extension_power(sides, weights, 8.0, k, n, 0.01) >= 0.8]  # training new policies instead
    assert new_seeds and min(new_seeds) > ext.cost
    lower = [x for x in (10, 20, 30, 50, 100) if x < ext.reevaluated_to]
    assert all(extension_power(sides, weights, 8.0, 0, x, 0.01, reevaluate=x) < 0.8 for x in lower)
    assert ext.describe().startswith(f"the kept seeds' policies re-evaluated at {ext.reevaluated_to} episodes")
    # a side that ran 20 episodes per task pairs on 4 with one that ran 4: re-evaluating at 20 or fewer reruns the
    # second side's cells alone
    uneven = _episode_sides((0.75, 0.5), (20, 4))
    assert [e.n.max() for e in uneven] == [20, 4]
    again = cheapest_extension(claim, uneven, 8.0, policies=2, alpha=0.01)
    assert again.added_seeds == 0 and again.reevaluated_to == ext.reevaluated_to <= 20
    assert again.cost == 8 * 10 * again.reevaluated_to
    # without the kept policies (an archive) re-evaluation is not offered: the cheapest new seeds, as counted above
    archived = cheapest_extension(claim, sides, 8.0, policies=2, alpha=0.01, reevaluable=False)
    assert archived is not None and archived.reevaluated_to == 0 and archived.cost == min(new_seeds)
    assert "re-evaluated" not in archived.describe()


def test_kept_policies_are_the_trained_ones_a_folder_holds(tmp_path):
    """A training folder counts when it has both its marker and its checkpoint; an archive's cells have neither."""
    from robomutual.experiments.grid import Cell
    from robomutual.experiments.layout import CELLS, POLICY_CHECKPOINT, TRAIN_DONE, kept_policies

    def training(method: str, seed: int, marker: bool, checkpoint: bool) -> None:
        cell = Cell("ambiguous", "visual", "text", method, seed)  # the runner's layout: cells/<id> beside the policy's
        folder = tmp_path / CELLS / cell.training_id
        (tmp_path / CELLS / cell.id).mkdir(parents=True)
        folder.mkdir(parents=True, exist_ok=True)
        if marker:
            (folder / TRAIN_DONE).write_text("{}")
        if checkpoint:
            (folder / POLICY_CHECKPOINT).mkdir(parents=True)

    training("robomutual", 0, marker=True, checkpoint=True)
    training("robomutual", 1, marker=True, checkpoint=False)  # its checkpoint deleted
    training("narrow", 0, marker=False, checkpoint=True)  # training stopped before it finished
    training("narrow", 12, marker=True, checkpoint=True)
    assert kept_policies(tmp_path) == {("ambiguous", "robomutual", "visual", 0), ("ambiguous", "narrow", "visual", 12)}
    assert kept_policies(tmp_path / "elsewhere") == set()
