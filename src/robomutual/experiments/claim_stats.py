"""The statistics behind the claims' verdicts (``claims``): a contrast of conditions' success rates with its
interval and p-value (paired on shared seeds, else Welch, floored by the episodes' binomial noise), the equivalence
test of "comparable", the verdict an interval gives, the pooled variance of a family of ablations with Dunnett's
many-to-one p, and Holm's adjustment."""

from __future__ import annotations

import numpy as np
from scipy.stats import multivariate_t, norm
from scipy.stats import t as student_t

from robomutual.experiments.claim_data import COMPARABLE_MARGIN, Episodes, shared_episodes, shared_seeds

HOLDS, FAILS, UNCLEAR = "holds", "does not hold", "cannot tell"

Z95 = 1.959963984540054


def _wider(tail: float, df: float, se_seeds: float, se_episodes: float) -> tuple[float, object, float, bool]:
    """The wider of the seeds' t-interval (``df``) and the episodes' z-interval, which decides a claim: its
    half-width, the distribution its p-value comes from, that distribution's standard error, and whether the seeds
    (not the episodes' binomial floor) decided."""
    t_half, z_half = float(student_t.ppf(tail, df)) * se_seeds, float(norm.ppf(tail)) * se_episodes
    return (t_half, student_t(df), se_seeds, True) if t_half >= z_half else (z_half, norm(), se_episodes, False)


def contrast_interval(sides: list[Episodes], weights: list[float], level: float = 0.95) -> dict:
    """``sum_i w_i x success_i`` in points with its ``level`` interval and two-sided p-value against 0: paired on the
    episodes of the seeds every side shares (at least 2), else Welch (two sides only); floored by the episodes'
    binomial noise. Also each side's success % on the episodes used (``pcs``) and their counts. ``interval`` is None
    with fewer than 2 seeds on a side."""
    shared = shared_seeds(*sides)
    if len(shared) >= 2:
        sides = list(shared_episodes(*sides))
    w = np.asarray(weights, dtype=float)
    values = [e.seed_values() for e in sides]
    variances = [e.seed_variances() for e in sides]
    stat = float(sum(wi * v.mean() for wi, v in zip(w, values, strict=True)))
    out = {"pcs": [e.pc_success for e in sides], "episodes": [e.episodes for e in sides]}
    tail = 1 - (1 - level) / 2
    if len(shared) >= 2:
        d = sum(wi * v for wi, v in zip(w, values, strict=True))
        n_seeds = len(shared)
        se_seeds, df = float(d.std(ddof=1) / np.sqrt(n_seeds)), n_seeds - 1
        se_episodes = float(np.sqrt(sum(wi ** 2 * var for wi, var in zip(w, variances, strict=True)).mean() / n_seeds))
        stat, how = float(d.mean()), f"paired on {n_seeds} seeds, {sides[0].episodes} shared episodes"
        out["paired"] = {"differences": d, "se_episodes": se_episodes}  # for pooling within a family of claims
    elif len(sides) == 2 and all(len(v) >= 2 for v in values):
        (va, vb), (wa, wb), f = values, variances, -w[1]
        qa, qb = va.var(ddof=1) / len(va), f ** 2 * vb.var(ddof=1) / len(vb)
        se_seeds = float(np.sqrt(qa + qb))
        df = (qa + qb) ** 2 / (qa ** 2 / (len(va) - 1) + qb ** 2 / (len(vb) - 1)) if qa + qb > 0 else 1.0
        se_episodes = float(np.sqrt(wa.mean() / len(va) + f ** 2 * wb.mean() / len(vb)))
        how = f"Welch, {len(va)} and {len(vb)} seeds"
    else:
        return {"statistic": stat, "interval": None, "p": float("nan"), "how": "fewer than 2 seeds shared by every side"
                if len(sides) > 2 else "fewer than 2 seeds on a side", **out}
    half, dist, se, _ = _wider(tail, df, se_seeds, se_episodes)
    out["p_of"] = (dist, se)  # for one-sided tests against a margin (comparable); dropped before reporting
    p_value = float(2 * dist.sf(abs(stat) / se)) if se > 0 else float(stat == 0)
    return {"statistic": stat, "interval": (stat - half, stat + half), "p": p_value, "how": how, **out}


def difference_interval(a: Episodes, b: Episodes, factor: float = 1.0, level: float = 0.95) -> dict:
    """``a - factor * b`` (see ``contrast_interval``), with the two sides' success % as ``a_pc`` / ``b_pc``."""
    out = contrast_interval([a, b], [1.0, -factor], level)
    out["a_pc"], out["b_pc"] = out["pcs"]
    return out


def comparable_p(stat: float, se: float, dist: object) -> float:
    """A "comparable" claim's p: the smaller of its equivalence test's (TOST, two one-sided tests that the
    difference is inside +-margin) and its non-equivalence test's (one-sided, that it is beyond the margin on its
    side): the p of the conclusion either way that its 90% interval can reach, as the verdicts are."""
    m = COMPARABLE_MARGIN
    if se <= 0:
        return 0.0 if abs(stat) != m else 1.0
    equivalent = max(dist.sf((stat + m) / se), dist.cdf((stat - m) / se))
    beyond = dist.sf((stat - m) / se) if stat >= 0 else dist.cdf((stat + m) / se)
    return float(min(equivalent, beyond))


def verdict_of(kind: str, lo: float, hi: float) -> str:
    m = COMPARABLE_MARGIN
    if kind == "comparable":
        return HOLDS if -m <= lo and hi <= m else FAILS if lo > m or hi < -m else UNCLEAR
    return HOLDS if lo > 0 else FAILS if hi < 0 else UNCLEAR


def pool_family(rows: list[dict], kinds: list[str], family_sides: list[list[Episodes]]) -> None:
    """Pool the seeds' spread over a family of claims that share side a (the ablations against Robo-MUTUAL): a
    two-way (arm x seed) additive model on every arm's per-seed success, over the seeds and episodes all arms share,
    gives the residual variance s^2 with (arms - 1)(seeds - 1) degrees of freedom; a claim's difference of two arms
    then has variance 2 s^2 / S, and its t-interval the family's df (8 for 9 ablations on 2 seeds, against 1 per claim
    alone), still floored by its own episodes' binomial noise. (Summing the claims' squared deviations of their
    differences instead would count the shared control arm once per claim: those differences are correlated, and
    such an interval is too narrow.) Assumes the seeds spread alike for every arm (the grid's ablations: about 0
    beyond binomial, REFERENCE section 11). Adds ``pooled`` (interval, df, verdict) to each member."""
    members = [(r, k, s) for r, k, s in zip(rows, kinds, family_sides, strict=True) if r.get("_paired") is not None]
    if len(members) < 2:
        return
    arms = [members[0][2][0]] + [s[1] for _, _, s in members]  # the shared control, then each claim's other arm
    try:
        common = shared_episodes(*arms)
    except ValueError:  # no episode all arms ran: nothing to pool over
        return
    n_seeds = len(common[0].seeds)
    if n_seeds < 2:
        return
    values = np.stack([e.seed_values() for e in common])  # (arms, seeds)
    residual = values - values.mean(1, keepdims=True) - values.mean(0, keepdims=True) + values.mean()
    df = (len(arms) - 1) * (n_seeds - 1)
    variance = 2 * float((residual ** 2).sum()) / df  # of one claim's per-seed difference
    for row, kind, _ in members:
        level = 0.90 if kind == "comparable" else 0.95
        half, dist, se, by_seeds = _wider(1 - (1 - level) / 2, df, np.sqrt(variance / n_seeds),
                                          row["_paired"]["se_episodes"])
        stat = row["statistic"]
        lo, hi = stat - half, stat + half
        row["pooled"] = {"ci": [lo, hi], "df": df, "level": level, "verdict": verdict_of(kind, lo, hi),
                         "members": len(members), "se": se, "test_df": df if by_seeds else 10 ** 6,
                         "floor_decides": not by_seeds}
        if kind == "comparable":  # TOST against the margin, with the pooled standard error
            row["pooled"]["p_tost"] = comparable_p(stat, se, dist)
    dunnett([r for r, k, _ in members if k == "greater"], df)


def many_to_one_p(t: float, comparisons: int, df: float) -> float:
    """Dunnett's two-sided many-to-one p of a statistic ``t``: P(max_j |T_j| >= |t|) for T multivariate t with
    ``df`` and correlation 1/2 between the ``comparisons`` (differences with one control at equal sizes, as the
    pooled family's arms are: they share seeds and episodes). scipy.stats.dunnett computes it from raw samples
    of a one-way layout, which the pooled arm x seed model is not; tests check this function against it."""
    k = comparisons
    if np.isnan(t):
        return float("nan")
    if not np.isfinite(t):
        return 0.0
    shape = np.full((k, k), 0.5) + 0.5 * np.eye(k)
    c = abs(t)
    inside = float(multivariate_t(loc=np.zeros(k), shape=shape, df=df).cdf(
        np.full(k, c), lower_limit=np.full(k, -c), maxpts=200_000 * k, random_state=0))
    return min(1.0, max(0.0, 1.0 - inside))


def dunnett(rows: list[dict], df: int) -> None:
    """Dunnett's many-to-one adjustment of the pooled "a beats b" tests that share side a (Robo-MUTUAL against each
    ablation, ``many_to_one_p``); a normal (df 10^6) for a claim whose interval the episodes' binomial floor
    decided, as its interval does. Adds ``p_dunnett`` to ``pooled``."""
    for row in rows:
        se = row["pooled"]["se"]
        t = abs(row["statistic"]) / se if se > 0 else np.inf
        row["pooled"]["p_dunnett"] = many_to_one_p(t, len(rows), row["pooled"].get("test_df", df))


def holm(p_values: list[float]) -> list[float]:
    """Holm's step-down adjustment (family-wise error): NaN p-values (claims without an interval) stay NaN."""
    return truncated_holm(p_values, 1.0)


def truncated_holm(p_values: list[float], gamma: float) -> list[float]:
    """The truncated Holm adjustment (Dmitrienko, Tamhane and Wiens 2008) with truncation ``gamma`` in [0, 1]: the
    i-th smallest of n p-values is held to level x (gamma / (n - i + 1) + (1 - gamma) / n), so its adjusted p is the
    running maximum of p / that factor (gamma 1: Holm; gamma 0: Bonferroni). Below 1 it lets a gatekeeping family
    pass on level x (1 - gamma) x rejected / n after a partial rejection (``gatekeeping_share``) with the family-wise
    error still controlled, which plain Holm does not. NaN p-values stay NaN."""
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma={gamma} must be in [0, 1]")
    order = sorted((p, i) for i, p in enumerate(p_values) if not np.isnan(p))
    n = len(order)
    adjusted, running = [float("nan")] * len(p_values), 0.0
    for rank, (p, i) in enumerate(order):
        running = max(running, min(1.0, p / (gamma / (n - rank) + (1 - gamma) / n)))
        adjusted[i] = running
    return adjusted


def truncated_holm_threshold(others: list[float], gamma: float, level: float) -> float:
    """The largest p a further claim could have and still be rejected at ``level`` by ``truncated_holm(gamma)``
    beside the family's ``others`` as they are: the level its own test must reach. It is the claim's step once the
    others it would rank behind are rejected; an unrejected claim ranked before it holds it back (the running maximum),
    so it must rank before that one. NaN p-values are left out, as ``truncated_holm`` leaves them."""
    def rejected(p: float) -> bool:
        return truncated_holm([*others, p], gamma)[-1] < level

    if not rejected(0.0):
        return 0.0
    low, high = 0.0, level  # rejected(low), and nothing at or above the family's level is rejected
    for _ in range(60):
        middle = (low + high) / 2
        low, high = (middle, high) if rejected(middle) else (low, middle)
    return low


def gatekeeping_share(rejected: int, tested: int, gamma: float) -> float:
    """The share of its level a family adjusted by ``truncated_holm(gamma)`` passes on to the next: all of it when
    every hypothesis was rejected, else (1 - gamma) x rejected / tested."""
    if tested == 0 or rejected == tested:
        return 1.0
    return (1 - gamma) * rejected / tested
