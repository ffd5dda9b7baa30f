"""The design helper: for a claim the grid could not decide, the seeds x episodes that would decide it, either way,
for an effect of its observed size, at 80% power.

A claim's per-seed statistic d_s = sum_i w_i x success_i(s) varies for two reasons: the episodes' binomial noise
(which more episodes per task shrink) and the seeds' own spread beyond it (which only more seeds average out;
``seed_spread``, estimated from the grid's per-seed differences minus their binomial part, floored at 0). With S
seeds and n episodes per task per side, the standard error of the mean difference is
sqrt((sigma_seed^2 + V_binomial(n)) / S), and the claim's two-sided t-test at level alpha (df S - 1) detects an
effect delta with power P(noncentral t(S - 1, |delta| / se) > t_(1 - alpha / 2)); delta is the observed statistic
(its distance from 0, whichever side it is on: the design decides "holds" or "does not hold"). For "comparable"
delta is its distance to the margin and the test is the claim's TOST (two one-sided tests at alpha, a 90%
interval at alpha 0.05): the nearer margin's one-sided test, P(noncentral t > t_(1 - alpha)). alpha is the level
the claim's verdict is held to after multiplicity: ``check_claims`` passes 0.05 / (the claims in its family), the
first step of Holm's procedure (a design that decides there decides at every later step). ``cheapest_extension``
instead adds seeds to those the grid has, which stay in the test at their own episodes' noise, and is sized at the
level the claim's own p must reach, the other claims' p as they are (``claim_stats.truncated_holm_threshold``). It
may also re-evaluate the kept seeds' policies at more episodes per task, which shrinks their noise for evaluation
episodes alone where the folder still has the policies (a grid keeps them; an archive does not, and a seed
imported from one trains again): the caller says which with ``reevaluable``. A cell raised to more episodes runs
all of them again: its first ones repeat exactly, since each episode's initial state and prompt depend on its seed,
task and index alone. Training one policy
costs about ``TRAIN_EPISODES`` evaluation episodes here (REFERENCE section 11), so the cheapest design is the one with
the fewest episode-equivalents.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq
from scipy.stats import nct
from scipy.stats import t as student_t

from robomutual.experiments.claim_data import (
    COMPARABLE_MARGIN,
    Claim,
    Episodes,
    shared_episodes,
    shared_seeds,
)

# one policy's training, in evaluation episodes of the built-in suite: about 1,100 s / 1.4 s with the epsilon head
# (REFERENCE section 11), and 585-720 with the quickstart's regression head (the main comparison's fourth pass,
# 2026-12-25, AVX-512 EPYC: 272-324 s a policy, feature caching included, over its own cells' mean 0.42-0.47 s
# an episode; 0.34-0.53 s over all of them)
TRAIN_EPISODES = 800
SEEDS = range(2, 11)
EPISODES_PER_TASK = (10, 20, 30, 50, 100)
TARGET_POWER = 0.8


@dataclass(frozen=True)
class Design:
    seeds: int
    episodes_per_task: int
    power: float
    cost: int  # episode-equivalents: policies trained x TRAIN_EPISODES + episodes evaluated
    alpha: float = 0.05  # the level the design was sized for

    def describe(self) -> str:
        return (f"{self.seeds} seeds x {self.episodes_per_task} episodes per task (power {self.power:.2f} at alpha "
                f"{self.alpha:.2g}, ~{self.cost:,} episode-equivalents)")


def _binomial_variance(sides: list[Episodes], weights: np.ndarray, n: int) -> float:
    """Variance of one seed's weighted statistic from the episodes alone, at ``n`` episodes per task per side, with
    each task's success rate pooled over the grid's seeds ((k + 1) / (n + 2))."""
    total = 0.0
    for w, e in zip(weights, sides, strict=True):
        p = (e.successes.sum(0) + 1) / (e.n.sum(0) + 2)
        total += w ** 2 * 1e4 * float((p * (1 - p) / n).sum()) / p.size ** 2
    return total


def _paired(sides: list[Episodes]) -> list[Episodes] | None:
    """The sides on their shared episodes, where they share at least 2 seeds (else None: nothing to pair on)."""
    return list(shared_episodes(*sides)) if len(shared_seeds(*sides)) >= 2 else None


def _seed_binomial_variances(sides: list[Episodes], weights: np.ndarray, at_least: int = 0) -> np.ndarray:
    """Each seed's binomial variance of the weighted statistic at the grid's own episodes (or, with ``at_least``,
    each (seed, task) re-evaluated at that many where it has fewer, each task's rate the (k + 1) / (m + 2) of its
    ``m`` episodes as they are: a task at 0 or 100% keeps the noise its few episodes give it)."""
    return sum(w ** 2 * e.seed_variances(at_least) for w, e in zip(weights, sides, strict=True))


def _grid_binomial_variance(sides: list[Episodes], weights: np.ndarray) -> float:
    """The mean over seeds of the weighted statistic's binomial variance at the grid's own episodes."""
    return float(_seed_binomial_variances(sides, weights).mean())


def _effect_to_decide(claim: Claim, statistic: float) -> float:
    """The distance to the verdict's boundary, either way: 0 for a claim, the margin for "comparable" (TOST)."""
    return abs(COMPARABLE_MARGIN - abs(statistic)) if claim.kind == "comparable" else abs(statistic)


def seed_spread(sides: list[Episodes], weights: np.ndarray) -> float:
    """The seeds' variance of the per-seed statistic beyond what their episodes' binomial noise explains (>= 0);
    ``sides`` paired (the same seeds, in the same order)."""
    values = sum(w * e.seed_values() for w, e in zip(weights, sides, strict=True))
    if len(values) < 2:
        return 0.0
    return max(0.0, float(values.var(ddof=1)) - _grid_binomial_variance(sides, weights))


def power(effect: float, sigma_seed2: float, binomial: float, seeds: int, alpha: float = 0.05,
          one_sided: bool = False) -> float:
    """Power of the seeds' t-test (two-sided at ``alpha``, or one-sided at ``alpha`` as each half of a TOST)."""
    se = np.sqrt((sigma_seed2 + binomial) / seeds)
    df = seeds - 1
    critical = student_t.ppf(1 - (alpha if one_sided else alpha / 2), df)
    return float(nct.sf(critical, df, abs(effect) / se)) if se > 0 else 1.0


def cheapest_design(claim: Claim, sides: list[Episodes], statistic: float, policies: int,
                    alpha: float = 0.05) -> Design | None:
    """The cheapest (seeds, episodes per task) reaching 80% power for an effect of ``statistic``'s size (None: not
    within 10 seeds x 100 episodes, a statistic exactly on the boundary, or sides sharing fewer than 2 seeds).
    ``policies``: distinct policies per seed the claim's sides need (one for a transfer claim, two for a baseline
    comparison). ``alpha``: the level the claim's verdict is held to (see the module's docstring)."""
    paired = _paired(sides)
    if paired is None:
        return None
    sides = paired
    weights = np.asarray(claim.weights(), dtype=float)
    effect = _effect_to_decide(claim, statistic)
    if effect == 0:
        return None
    sigma2, tasks = seed_spread(sides, weights), sides[0].n.shape[1]
    best: Design | None = None
    for n in EPISODES_PER_TASK:
        binomial = _binomial_variance(sides, weights, n)
        for s in SEEDS:
            pw = power(effect, sigma2, binomial, s, alpha, one_sided=claim.kind == "comparable")
            if pw >= TARGET_POWER:
                cost = s * (policies * TRAIN_EPISODES + len(sides) * n * tasks)
                if best is None or cost < best.cost:
                    best = Design(s, n, pw, cost, alpha)
                break
    return best


@dataclass(frozen=True)
class Extension:
    """Seeds to add to those a grid already shares, all at one count of episodes per task, and / or the kept seeds'
    policies re-evaluated at more episodes per task."""

    added_seeds: int
    episodes_per_task: int  # of the added seeds (with none added, the kept seeds' re-evaluation)
    seeds: int  # in all: the grid's shared seeds plus the added ones
    power: float
    cost: int  # episode-equivalents of the added seeds and of the kept seeds' re-evaluations
    alpha: float
    reevaluated_to: int = 0  # the kept seeds' episodes per task after re-evaluation (0: kept as they are)

    def describe(self) -> str:
        tail = f"power {self.power:.2f} at alpha {self.alpha:.2g}, ~{self.cost:,} episode-equivalents"
        again = f"the kept seeds' policies re-evaluated at {self.reevaluated_to} episodes per task"
        if self.added_seeds == 0:
            return f"{again}, {self.seeds} seeds, none added ({tail})"
        added = f"+{self.added_seeds} seed{'s' if self.added_seeds > 1 else ''} x {self.episodes_per_task} episodes per task"
        return f"{added}{' and ' + again if self.reevaluated_to else ''}, {self.seeds} in all ({tail})"


def _reevaluation_episodes(sides: list[Episodes], paired: list[Episodes], n: int) -> int:
    """The episodes re-evaluating the paired seeds at ``n`` per task costs, counted on each side's own cells: a cell
    with fewer than ``n`` episodes of some task runs all of its tasks again at ``n`` (the grid reruns a raised cell
    whole), a cell with ``n`` or more of each runs nothing."""
    total = 0
    for e in sides:
        for s in paired[0].seeds:
            row = e.n[e.seeds.index(s)]
            total += n * row.size if row.min() < n else 0
    return total


def extension_power(sides: list[Episodes], weights: np.ndarray, effect: float, added: int, n: int, alpha: float,
                    one_sided: bool = False, reevaluate: int = 0) -> float:
    """Power of the claim's t-test over its shared seeds as they are (or re-evaluated at ``reevaluate`` episodes per
    task) plus ``added`` seeds at ``n`` episodes per task.

    The seeds enter the t-test with equal weight whatever their episodes, so the mean difference's variance is the
    mean of the seeds' variances over their count: the grid's seeds at their own binomial variance, the added ones at
    ``n``'s, each plus the seeds' spread (estimated from the grid's episodes as they are). A t-test on seeds of
    unequal variance is near, not exactly, t with S - 1 degrees of freedom: in simulations of 7 mixed designs like
    the main comparison's (3 seeds at 10 episodes per task, 0-10 added at 50-100) it rejected 0.00-0.05 more often
    than predicted, once 0.004 less (tests/experiments/test_power.py checks one), before the binomial floor of the
    claims' test takes some of that back. The opposite mix, quiet re-evaluated seeds and noisier added ones, rejected
    up to 0.02 less often than predicted where one to three noisy seeds joined ten quiet ones, and more often where
    they were a larger share (4 designs simulated, 2026-12-25). ``sides`` paired."""
    kept = _seed_binomial_variances(sides, weights, reevaluate)
    binomial = np.concatenate([kept, np.full(added, _binomial_variance(sides, weights, n))]).mean()
    return power(effect, seed_spread(sides, weights), float(binomial), len(kept) + added, alpha, one_sided)


def cheapest_extension(claim: Claim, sides: list[Episodes], statistic: float, policies: int,
                       alpha: float = 0.05, reevaluable: bool = True) -> Extension | None:
    """The cheapest way to reach 80% power for an effect of ``statistic``'s size from the grid's seeds: k new seeds
    at n episodes per task (up to 10), the kept seeds as they are or their policies re-evaluated at r episodes per
    task, or the re-evaluation alone (None: nothing within those, a statistic on the boundary, or sides sharing fewer
    than 2 seeds). Unlike ``cheapest_design`` it counts what the grid has: seeds at few episodes per task stay in the
    t-test at their noise, which more episodes for the new seeds cannot average away, but which re-evaluating their
    kept policies can. ``reevaluable``: whether the kept seeds' policies are at hand (an archive keeps none; training
    them again makes other policies, so only new seeds are considered then)."""
    paired = _paired(sides)
    if paired is None:
        return None
    weights = np.asarray(claim.weights(), dtype=float)
    effect = _effect_to_decide(claim, statistic)
    if effect == 0:
        return None
    tasks, kept_seeds, one_sided = paired[0].n.shape[1], len(paired[0].seeds), claim.kind == "comparable"
    fewest = min(float(e.n.min()) for e in paired)
    best: Extension | None = None
    raised = [x for x in EPISODES_PER_TASK if x > fewest] if reevaluable else []
    for r in (0, *raised):  # 0: the kept seeds as they are
        extra = _reevaluation_episodes(sides, paired, r) if r else 0
        if r:
            pw = extension_power(paired, weights, effect, 0, r, alpha, one_sided, reevaluate=r)
            if pw >= TARGET_POWER and (best is None or extra < best.cost):
                best = Extension(0, r, kept_seeds, pw, extra, alpha, r)
        for n in EPISODES_PER_TASK:
            for k in range(1, 11):
                pw = extension_power(paired, weights, effect, k, n, alpha, one_sided, reevaluate=r)
                if pw >= TARGET_POWER:
                    cost = extra + k * (policies * TRAIN_EPISODES + len(paired) * n * tasks)
                    if best is None or cost < best.cost:
                        best = Extension(k, n, kept_seeds + k, pw, cost, alpha, r)
                    break
    return best


def minimum_detectable_effect(claim: Claim, sides: list[Episodes], alpha: float = 0.05) -> float | None:
    """The smallest effect (points) the grid's own design detects with 80% power at ``alpha`` (two-sided): its shared
    seeds and episodes per task, its seed spread (None with fewer than 2 shared seeds, or above 100 points)."""
    paired = _paired(sides)
    if paired is None:
        return None
    weights = np.asarray(claim.weights(), dtype=float)
    sigma2, binomial = seed_spread(paired, weights), _grid_binomial_variance(paired, weights)
    n_seeds = len(paired[0].seeds)

    def short_of_target(effect: float) -> float:
        return power(effect, sigma2, binomial, n_seeds, alpha) - TARGET_POWER

    if short_of_target(100.0) < 0:
        return None
    return float(brentq(short_of_target, 1e-6, 100.0))
