"""Claims tested on episodes: calibration under the null, verdicts, pairing, the seed level, the blind gate."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import t as student_t

from robomutual.experiments.claim_data import Claim, Episodes
from robomutual.experiments.claim_stats import FAILS, HOLDS, UNCLEAR, difference_interval
from robomutual.experiments.claims import (
    check_claim,
    check_claims,
    collect,
    condition_intervals,
    paper_claims,
)


def _episodes(rates_per_seed: list[list[float]], n: int = 20) -> Episodes:
    """Seeds x tasks success rates (multiples of 1/n) as episode counts."""
    rates = np.asarray(rates_per_seed, dtype=float)
    return Episodes(list(range(rates.shape[0])), [f"t{i}" for i in range(rates.shape[1])],
                    np.full(rates.shape, float(n)), np.round(rates * n))


GREATER = Claim("2", "a beats b", ("a", "v", "t"), ("b", "v", "t"))


@pytest.mark.parametrize("seeds", [2, 3])
def test_a_null_difference_is_called_rarely_when_seeds_differ(seeds):
    # both sides have the same expected success, each seed its own true rate (spread 10 points), 10 tasks x 10
    # episodes: a verdict other than "cannot tell" is a false call. (A percentile bootstrap calls 17-21%.)
    rng = np.random.default_rng(seeds)
    calls = 0
    for _ in range(400):
        sides = []
        for _side in range(2):
            p = np.clip(0.5 + 0.1 * rng.standard_normal((seeds, 1)), 0, 1) * np.ones((seeds, 10))
            sides.append(Episodes(list(range(seeds)), [f"t{i}" for i in range(10)], np.full((seeds, 10), 10.0),
                                  rng.binomial(10, p).astype(float)))
        calls += check_claim(GREATER, *sides)["verdict"] != UNCLEAR
    assert calls / 400 <= 0.075


def test_verdicts_follow_the_interval():
    good, bad = _episodes([[0.9] * 2] * 3, n=50), _episodes([[0.4] * 2] * 3, n=50)
    assert check_claim(GREATER, good, bad)["verdict"] == HOLDS
    assert check_claim(GREATER, bad, good)["verdict"] == FAILS
    one_seed = check_claim(GREATER, _episodes([[1.0]], n=100), _episodes([[0.0]], n=100))
    assert one_seed["verdict"] == UNCLEAR and "fewer than 2 seeds" in one_seed["test"]  # no seed spread known

    ratio = Claim("1", "a reaches 0.8 b", ("a", "v", "t"), ("b", "v", "v"), "ratio", 0.8)
    near, full = _episodes([[0.46] * 2] * 3, n=200), _episodes([[0.5] * 2] * 3, n=200)  # 0.92 x
    out = check_claim(ratio, near, full)
    assert out["statistic"] == pytest.approx(46 - 0.8 * 50) and out["verdict"] == HOLDS
    assert out["ratio"] == pytest.approx(0.92)
    # identical seeds: the interval is the episodes' binomial one, 1.96 x its standard error
    se = np.sqrt((1e4 * 2 * 0.46 * 0.54 / 200 / 4 + 0.64 * 1e4 * 2 * 0.25 / 200 / 4) / 3)
    assert out["ci95"][1] - out["ci95"][0] == pytest.approx(2 * 1.96 * se, rel=1e-3)
    assert check_claim(ratio, _episodes([[0.2] * 2] * 3, n=50), full)["verdict"] == FAILS  # 0.4 x

    comparable = Claim("3", "comparable", ("a", "v", "t"), ("b", "v", "t"), "comparable")
    assert check_claim(comparable, full, _episodes([[0.52] * 2] * 3, n=200))["verdict"] == HOLDS
    assert check_claim(comparable, good, bad)["verdict"] == FAILS  # 50 points apart
    assert check_claim(comparable, _episodes([[0.6]] * 3, n=5), _episodes([[0.4]] * 3, n=5))["verdict"] == UNCLEAR


def test_the_seed_level_uses_t_quantiles():
    # per-seed differences 10, 20, 30 with negligible episode noise: mean 20 +- t(2) x 10 / sqrt(3)
    a = _episodes([[0.5], [0.6], [0.7]], n=10**6)
    b = _episodes([[0.4], [0.4], [0.4]], n=10**6)
    lo, hi = check_claim(GREATER, a, b)["ci95"]
    half = 4.302652729749462 * 10 / np.sqrt(3)
    assert (lo, hi) == (pytest.approx(20 - half, abs=0.05), pytest.approx(20 + half, abs=0.05))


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
    # a is b plus 10 points on every seed, while seeds differ by 30 points: paired, the gap is clear
    b = _episodes([[0.2], [0.5], [0.8]], n=2000)
    a = _episodes([[0.3], [0.6], [0.9]], n=2000)
    paired = check_claim(GREATER, a, b)
    unpaired_b = Episodes([10, 11, 12], b.tasks, b.n, b.successes)  # other seeds: Welch
    unpaired = check_claim(GREATER, a, unpaired_b)
    assert paired["verdict"] == HOLDS and "paired on 3 seeds" in paired["test"]
    assert unpaired["verdict"] == UNCLEAR and "Welch" in unpaired["test"]
    # partly shared seeds pair on the shared ones
    partial = Episodes([0, 1], b.tasks, b.n[:2], b.successes[:2])
    assert "paired on 2 seeds" in check_claim(GREATER, a, partial)["test"]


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
    claims = check_claims(results)
    assert [c["claim"] for c in claims] == ["beats the narrow encoder, trained on visual goals, prompted with text"]
    assert claims[0]["episodes"] == [12, 6] and claims[0]["seeds"] == [2, 1]
    mean, interval = condition_intervals(results)[("ambiguous", "robomutual", "visual", "text")]
    assert mean == pytest.approx(50.0) and interval[0] < 50 < interval[1]
    assert condition_intervals(results)[("ambiguous", "narrow", "visual", "text")][1] is None  # one seed


def _conditions(tmp_path, rates: dict[tuple[str, str], float], seeds=(0, 1, 2), n=200):
    """Cells of robomutual trained on visual goals with these success rates per eval modality."""
    out = []
    for (train, ev), rate in rates.items():
        for s in seeds:
            k = round(rate * n)
            out.append(_cell(tmp_path, "robomutual", train, ev, s, {"x": [1] * k + [0] * (n - k)}))
    return out


def test_transfer_counts_only_where_the_blind_control_shows_the_prompt_is_used(tmp_path):
    (tmp_path / "ignored").mkdir()
    (tmp_path / "used").mkdir()
    (tmp_path / "none").mkdir()
    # a policy that ignores its prompt: every modality and the blind control at 50%
    ignored = check_claims(_conditions(tmp_path / "ignored", {("visual", "visual"): 0.5, ("visual", "text"): 0.5,
                                                               ("visual", "blind"): 0.5}))
    transfer = next(c for c in ignored if c["claim"].startswith("transfers"))
    assert transfer["verdict"] == UNCLEAR and transfer["measured_verdict"] == HOLDS
    assert "does not show" in transfer["test"]
    used = check_claims(_conditions(tmp_path / "used", {("visual", "visual"): 0.8, ("visual", "text"): 0.75,
                                                        ("visual", "blind"): 0.1}))
    assert {c["claim"]: c["verdict"] for c in used} == {
        "uses its prompt: trained on visual goals, visual prompts beat the blind control": HOLDS,
        "uses its prompt across modalities: trained on visual goals, text prompts beat the blind control": HOLDS,
        "transfers: trained on visual goals, text prompts reach 0.8 x visual prompts": HOLDS,
        "transfers, blind-normalised: trained on visual goals, text prompts keep 0.8 of what visual prompts gain over "
        "the blind control": HOLDS}
    none = check_claims(_conditions(tmp_path / "none", {("visual", "visual"): 0.8, ("visual", "text"): 0.75}))
    assert none[0]["verdict"] == UNCLEAR and "no blind control" in none[0]["test"]


def test_paper_claims_cover_the_grids_ablation_methods():
    texts = [c.text for c in paper_claims({"robomutual", "gaussian_0.1", "gaussian_0.5", "alpha_0.5"})]
    assert "(b) cosine noise beats Gaussian noise std 0.1" in texts and "(c) alpha 0.2 and alpha 0.5 are comparable" in texts
    assert sum(t.startswith("transfers:") for t in texts) == 2  # both directions, as ratios
    assert sum(t.startswith("transfers, blind-normalised") for t in texts) == 2  # and as kept fractions


def test_arms_are_compared_on_the_episodes_both_ran(tmp_path):
    """An ablation with 6 episodes per task against Robo-MUTUAL's 10: on the 6 initial states both ran they agree
    exactly, so the claim's statistic is 0 and its a % / b % are those episodes' (Robo-MUTUAL's last 4 episodes,
    all failures here, would otherwise lower it by 13.3 points)."""
    results = []
    for seed in (0, 1, 2):
        shared = {"x": [1, 0, 1, 1, 0, 1], "y": [0, 1, 1, 0, 0, 1]}
        results.append(_cell(tmp_path, "robomutual", "visual", "text", seed,
                             {task: [*v, 0, 0, 0, 0] for task, v in shared.items()}))
        results.append(_cell(tmp_path, "no_noise", "visual", "text", seed, shared))
    (claim,) = [c for c in check_claims(results) if c["claim"] == "(b) cosine noise beats no noise"]
    assert claim["statistic"] == pytest.approx(0.0)
    assert claim["a_pc"] == pytest.approx(claim["b_pc"]) == pytest.approx(100 * 7 / 12)
    assert claim["episodes"] == [36, 36] and "36 shared episodes" in claim["test"]
    everything = collect(results)[("ambiguous", "robomutual", "visual", "text")]
    assert everything.pc_success == pytest.approx(100 * 7 / 20)  # the condition itself keeps all its episodes


def test_a_task_at_0_or_100_percent_still_has_binomial_noise():
    perfect = _episodes([[1.0, 0.0], [1.0, 0.0]], n=10)
    assert (perfect.seed_variances() > 0).all()
    # two arms that both score 100% / 0% on every episode: the interval still has a width (of the episodes' noise)
    result = check_claim(GREATER, perfect, _episodes([[1.0, 0.0], [1.0, 0.0]], n=10))
    lo, hi = result["ci95"]
    assert lo < 0 < hi and hi - lo > 5


def test_comparable_is_an_equivalence_test_at_5_percent():
    """TOST at 5%: the 90% interval inside the +-10 margin is enough. Per-seed differences -4, -6, -8: the 90%
    t-interval is -6 +- 2.92 x 1.15 = [-9.4, -2.6] (holds), the 95% one would reach -11.0."""
    comparable = Claim("3", "a and b are comparable", ("a", "v", "t"), ("b", "v", "t"), "comparable")
    a = _episodes([[0.5] * 10] * 3, n=100)
    b = _episodes([[0.54] * 10, [0.56] * 10, [0.58] * 10], n=100)
    result = check_claim(comparable, a, b)
    assert result["verdict"] == HOLDS and result["level"] == 0.90
    assert result["ci95"][0] == pytest.approx(-6 - 2.919986 * 2 / np.sqrt(3), abs=1e-3)
    assert difference_interval(a, b, level=0.95)["interval"][0] < -10


def test_condition_intervals_stay_within_0_and_100(tmp_path):
    results = [_cell(tmp_path, "robomutual", "visual", "visual", s, {"x": [1] * 10, "y": [1] * (9 + s) + [0] * (1 - s)})
               for s in (0, 1)]
    mean, (lo, hi) = condition_intervals(results)[("ambiguous", "robomutual", "visual", "visual")]
    assert mean == pytest.approx(97.5) and 0 <= lo < mean and hi == 100.0  # t(1) would reach 129


def test_a_cross_modal_claim_is_gated_by_the_cross_modal_control(tmp_path):
    """Visual prompts beat the blind control (+6 points), text prompts do not (+1): "text reaches 0.8 x visual"
    (45 vs 40) would pass for a policy that ignores text prompts, so it counts only if text beats blind."""
    results = _conditions(tmp_path, {("visual", "visual"): 0.50, ("visual", "text"): 0.45, ("visual", "blind"): 0.44},
                          n=2000)
    by_claim = {c["claim"]: c for c in check_claims(results)}
    assert by_claim["uses its prompt: trained on visual goals, visual prompts beat the blind control"]["verdict"] == HOLDS
    transfer = by_claim["transfers: trained on visual goals, text prompts reach 0.8 x visual prompts"]
    assert transfer["measured_verdict"] == HOLDS and transfer["verdict"] == UNCLEAR
    assert "text prompts of policies trained on visual" in transfer["test"]
    # its own test decided it: what would decide it is its gate's evidence, not more of its own
    assert transfer["p_holm"] < 0.05 and "waits on its gate" in transfer["design"] and "extension" not in transfer


def test_projected_prompts_are_claimed_beside_the_prompt_as_it_is_and_gated_by_their_own_blind_control(tmp_path):
    """Text as it is at 40%, projected onto the bank at 70%: projection beats it, and transfers (70 >= 0.8 x 80) where
    projected prompts beat blind (10%); with blind at 70% the transfer claim would pass for a prompt-ignoring
    policy and is gated, while "beats the prompt as it is" (not a claim such a policy could pass) stands."""
    rates = {("visual", "visual"): 0.80, ("visual", "text"): 0.40, ("visual", "text:bank"): 0.70,
             ("visual", "blind"): 0.10}
    (tmp_path / "used").mkdir()
    by_claim = {c["claim"]: c for c in check_claims(_conditions(tmp_path / "used", rates, n=400))}
    beats = by_claim["projection (bank) beats the prompt as it is: trained on visual goals, text prompts"]
    transfer = by_claim["transfers with projection (bank): trained on visual goals, projected text prompts reach 0.8 x "
                        "visual prompts"]
    use = by_claim["uses its prompt across modalities, projected (bank): trained on visual goals, projected text "
                   "prompts beat the blind control"]
    assert (beats["a_pc"], beats["b_pc"]) == (pytest.approx(70), pytest.approx(40))
    assert beats["verdict"] == HOLDS and transfer["verdict"] == HOLDS and use["verdict"] == HOLDS
    assert transfer["statistic"] == pytest.approx(70 - 0.8 * 80)
    assert not any("paired" in c for c in by_claim)  # no paired cells: no paired claims
    (tmp_path / "as_is").mkdir()  # the paper's verdicts are the same without the projected cells
    as_is = {c["claim"]: c["verdict"] for c in check_claims(_conditions(
        tmp_path / "as_is", {k: v for k, v in rates.items() if k[1] != "text:bank"}, n=400))}
    assert as_is == {claim: by_claim[claim]["verdict"] for claim in as_is}
    (tmp_path / "blind").mkdir()
    gated = {c["claim"]: c for c in check_claims(_conditions(tmp_path / "blind", {**rates, ("visual", "blind"): 0.70},
                                                             n=400))}
    transfer = gated[transfer["claim"]]
    assert transfer["verdict"] == UNCLEAR and transfer["measured_verdict"] == HOLDS


def test_the_kept_fraction_claim_tests_what_the_prompt_buys_over_blind(tmp_path):
    """Raw ratio 0.83 (passes 0.8 x), but of the 30 points visual prompts buy over blind, text keeps 20: 0.67."""
    results = _conditions(tmp_path, {("visual", "visual"): 0.60, ("visual", "text"): 0.50, ("visual", "blind"): 0.30},
                          n=2000)
    by_claim = {c["claim"]: c for c in check_claims(results)}
    ratio = by_claim["transfers: trained on visual goals, text prompts reach 0.8 x visual prompts"]
    kept = by_claim["transfers, blind-normalised: trained on visual goals, text prompts keep 0.8 of what visual "
                    "prompts gain over the blind control"]
    assert ratio["verdict"] == HOLDS and ratio["statistic"] == pytest.approx(50 - 0.8 * 60)
    assert kept["statistic"] == pytest.approx((50 - 30) - 0.8 * (60 - 30))
    assert kept["kept"] == pytest.approx(20 / 30) and kept["verdict"] == FAILS and kept["c_pc"] == pytest.approx(30)


def test_p_values_agree_with_the_intervals_and_holm_adjusts_them():
    from scipy.stats import norm, ttest_rel

    from robomutual.experiments.claim_stats import holm

    rng = np.random.default_rng(0)
    seeds_decided = floor_decided = significant = 0
    for draw in range(40):
        # every other draw has a real effect, so that both sides of p = 0.05 are checked many times
        shift = 0.3 if draw % 2 else 0.0
        a = _episodes(rng.uniform(0.2, 0.8, (3, 4)), n=20)
        b = _episodes(np.clip(rng.uniform(0.2, 0.8, (3, 4)) - shift, 0.0, 1.0), n=20)
        result = check_claim(GREATER, a, b)
        lo, hi = result["ci95"]
        assert (result["p"] < 0.05) == (lo > 0 or hi < 0), result
        significant += result["p"] < 0.05
        # the p-value against independent formulas: scipy's paired t-test on the per-seed values where the seeds'
        # interval is the wider one, else the z-test of the episodes' binomial standard error
        d = a.seed_values() - b.seed_values()
        t_half = student_t.ppf(0.975, 2) * d.std(ddof=1) / np.sqrt(3)
        se_episodes = np.sqrt((a.seed_variances() + b.seed_variances()).mean() / 3)
        if t_half >= 1.959963984540054 * se_episodes:
            seeds_decided += 1
            assert result["p"] == pytest.approx(ttest_rel(a.seed_values(), b.seed_values()).pvalue, rel=1e-9)
            assert hi - lo == pytest.approx(2 * t_half)
        else:
            floor_decided += 1
            assert result["p"] == pytest.approx(2 * norm.sf(abs(d.mean()) / se_episodes), rel=1e-9)
    assert seeds_decided and floor_decided  # both branches were checked
    assert 5 <= significant <= 35, significant  # and both verdicts, many times each
    adjusted = holm([0.01, 0.04, 0.03, float("nan")])
    assert adjusted[:3] == pytest.approx([0.03, 0.06, 0.06]) and np.isnan(adjusted[3])
    # against the definition: the k-th smallest p times (m - k + 1), made monotone, capped at 1
    p = rng.uniform(0, 0.3, 12).tolist()
    ranked = sorted(range(12), key=lambda i: p[i])
    expected, running = [0.0] * 12, 0.0
    for k, i in enumerate(ranked):
        running = max(running, min(1.0, (12 - k) * p[i]))
        expected[i] = running
    assert holm(p) == pytest.approx(expected)


def test_pooling_a_family_uses_the_two_way_residual_of_its_arms():
    """A control and three ablations on 3 seeds: the pooled variance of a difference is 2 s^2, s^2 the residual
    of the additive arm + seed model over all four arms, with (4 - 1)(3 - 1) = 6 df (independent formula below);
    summing the claims' own squared deviations would reuse the control arm once per claim."""
    from robomutual.experiments.claim_stats import pool_family

    control = _episodes([[0.60] * 5, [0.70] * 5, [0.50] * 5], n=1000)
    arms = [_episodes([[r] * 5 for r in rates], n=1000) for rates in ((0.50, 0.62, 0.41), (0.58, 0.66, 0.52),
                                                                       (0.30, 0.45, 0.20))]
    rows = []
    for arm in arms:
        result = check_claim(GREATER, control, arm)
        rows.append({"statistic": result["statistic"], "_paired": result["_paired"]})
    pool_family(rows, ["greater"] * 3, [[control, arm] for arm in arms])
    y = np.array([[60, 70, 50], [50, 62, 41], [58, 66, 52], [30, 45, 20]], dtype=float)
    residual = y - y.mean(1, keepdims=True) - y.mean(0, keepdims=True) + y.mean()
    s2 = (residual ** 2).sum() / 6
    half = student_t.ppf(0.975, 6) * np.sqrt(2 * s2 / 3)
    for row in rows:
        assert row["pooled"]["df"] == 6 and not row["pooled"]["floor_decides"]
        assert row["pooled"]["ci"] == pytest.approx([row["statistic"] - half, row["statistic"] + half])
    assert [r["pooled"]["verdict"] for r in rows] == [HOLDS, UNCLEAR, HOLDS]  # +9, +1.3, +28.3 against +-7.5


def test_truncated_holm_is_holm_or_bonferroni_at_its_ends_and_keeps_a_gatekeeping_chain_at_5_percent():
    from robomutual.experiments.claim_stats import gatekeeping_share, holm, truncated_holm

    p = [0.01, 0.04, 0.03, float("nan"), 0.002]
    n = 4
    order = sorted(x for x in p if x == x)
    expected_holm = np.maximum.accumulate([min(1, (n - i) * x) for i, x in enumerate(order)])
    assert sorted(x for x in holm(p) if x == x) == pytest.approx(expected_holm)
    assert sorted(x for x in truncated_holm(p, 0.0) if x == x) == pytest.approx(
        np.maximum.accumulate([min(1, n * x) for x in order]))  # Bonferroni
    assert np.isnan(truncated_holm(p, 0.5)[3])
    # the chain of the claims' families: three false nulls (always rejected) and one true null, then a family of one
    # true null tested at what the first passes on; the error rate is P(first's true null rejected) + P(not) x level
    alpha, false = 0.05, [1e-12] * 3

    def chain_error(gamma: float, share: float) -> float:
        # the largest p of the true null the first family rejects (its critical value), found on the function itself
        grid = np.linspace(0, alpha, 20001)
        critical = max(t for t in grid if truncated_holm([*false, t], gamma)[3] < alpha)
        return critical + (1 - critical) * alpha * share

    assert chain_error(1.0, 3 / 4) > 0.08  # the old rule, plain Holm then 0.05 x 3/4 passed on: 0.086
    assert chain_error(0.5, gatekeeping_share(3, 4, 0.5)) <= alpha + 1e-6  # truncated: 0.031 + 0.969 x 0.019
    assert gatekeeping_share(4, 4, 0.5) == 1.0 and gatekeeping_share(0, 4, 0.5) == 0.0


@pytest.mark.parametrize("others, gamma", [([0.03], 1.0), ([0.02, 0.03], 1.0), ([0.8], 0.5),
                                            ([0.3, 0.6, 0.001], 0.5), ([0.001, 0.002, 0.004], 0.5),
                                            ([0.001, float("nan")], 1.0)])
def test_the_level_a_claim_must_reach_is_set_by_the_claims_before_it(others, gamma):
    """``truncated_holm_threshold`` against the step-down rule written out: the claim ranks behind the m others
    rejected in sequence (the i-th smallest below level x (gamma / (n - i) + (1 - gamma) / n)), and must pass step
    m + 1, level x (gamma / (n - m) + (1 - gamma) / n). An unrejected claim before it holds it back."""
    from robomutual.experiments.claim_stats import truncated_holm_threshold

    level = 0.05
    ranked = sorted(p for p in others if not np.isnan(p))
    n = len(ranked) + 1
    m = 0
    while m < len(ranked) and ranked[m] < level * (gamma / (n - m) + (1 - gamma) / n):
        m += 1
    expected = level * (gamma / (n - m) + (1 - gamma) / n)
    assert truncated_holm_threshold(others, gamma, level) == pytest.approx(expected, rel=1e-9)


def test_dunnett_with_one_comparison_is_the_t_test_and_adjusts_between_raw_and_bonferroni():
    from robomutual.experiments.claim_stats import dunnett

    one = [{"statistic": 5.0, "pooled": {"se": 2.0}}]
    dunnett(one, df=9)
    assert one[0]["pooled"]["p_dunnett"] == pytest.approx(2 * student_t.sf(2.5, 9), abs=2e-4)
    rows = [{"statistic": s, "pooled": {"se": 2.0}} for s in (5.0, 1.0, -3.0, 0.5)]
    dunnett(rows, df=9)
    raw = 2 * student_t.sf(2.5, 9)
    assert raw < rows[0]["pooled"]["p_dunnett"] < 4 * raw


def test_a_verdict_needs_its_family_adjusted_p_below_5_percent_and_the_gate_reads_the_adjusted_verdict(tmp_path):
    """Two prompt-use claims at p 0.026 each: each holds alone, neither after the family's truncated Holm (0.052),
    so the transfer claims they gate (p 0.001 themselves) cannot be told either."""
    rows = check_claims(_conditions(tmp_path, {("visual", "visual"): 0.59, ("visual", "text"): 0.59,
                                               ("visual", "blind"): 0.5}, n=100))
    prompt_use = [r for r in rows if r["group"] == "0"]
    assert len(prompt_use) == 2
    for row in prompt_use:
        assert row["p"] < 0.05 <= row["p_holm"]
        assert row["verdict"] == UNCLEAR and row["unadjusted_verdict"] == HOLDS
        assert row["adjustment"] == "truncated Holm (gamma 0.5) over the 2 prompt-use claims at 0.05"
        assert "p 0.05" in row["test"]
        # adding seeds is sized at the claim's own Holm step: 0.05 x p / adjusted p, here 0.025 (the two p tie)
        assert "alpha 0.025" in row["extension"] and row["extension"].startswith("+")
    transfer = next(r for r in rows if r["claim"].startswith("transfers: trained on visual"))
    assert transfer["p_holm"] < 0.05 and transfer["verdict"] == UNCLEAR and transfer["measured_verdict"] == HOLDS
    assert "does not show" in transfer["test"]
    for row in rows:  # no verdict either way without its adjusted p below 0.05
        assert row["verdict"] == UNCLEAR or row["p_holm"] < 0.05


def test_many_to_one_p_is_scipys_dunnett_on_a_one_way_layout():
    from scipy.stats import dunnett as scipy_dunnett

    from robomutual.experiments.claim_stats import many_to_one_p

    rng = np.random.default_rng(3)
    for k, n in ((2, 4), (3, 5), (5, 3)):
        control = rng.normal(0, 1, n)
        groups = [rng.normal(0.9 * j, 1, n) for j in range(k)]
        expected = scipy_dunnett(*groups, control=control).pvalue
        df = (k + 1) * (n - 1)
        s2 = sum(((g - g.mean()) ** 2).sum() for g in [control, *groups]) / df
        for g, p in zip(groups, expected, strict=True):
            t = (g.mean() - control.mean()) / np.sqrt(2 * s2 / n)
            assert many_to_one_p(t, k, df) == pytest.approx(p, abs=2e-3)


def test_a_pooled_ablation_holds_only_below_its_dunnett_or_holm_p():
    from robomutual.experiments.claims import _adjust_pooled

    beats = [{"pooled": {"verdict": HOLDS, "p_dunnett": p}} for p in (0.01, 0.07)]
    comparable = [{"pooled": {"verdict": HOLDS, "p_tost": p}} for p in (0.02, 0.03)]  # Holm: 0.04, 0.04
    lone = [{"pooled": {"verdict": HOLDS, "p_tost": 0.03}}, {"pooled": {"verdict": HOLDS, "p_tost": 0.04}}]
    _adjust_pooled([(r, "greater") for r in beats] + [(r, "comparable") for r in comparable])
    assert [r["pooled"]["verdict"] for r in beats] == [HOLDS, UNCLEAR]
    assert beats[1]["pooled"]["unadjusted_verdict"] == HOLDS and "Dunnett over 2" in beats[1]["pooled"]["adjustment"]
    assert [r["pooled"]["verdict"] for r in comparable] == [HOLDS, HOLDS]
    assert comparable[0]["pooled"]["p_holm"] == pytest.approx(0.04)
    _adjust_pooled([(r, "comparable") for r in lone])  # Holm: 0.06, 0.06
    assert [r["pooled"]["verdict"] for r in lone] == [UNCLEAR, UNCLEAR]


def _method_cells(tmp_path, rates: dict[tuple[str, str, str], float], seeds=(0, 1, 2), n=200):
    out = []
    for (method, train, ev), rate in rates.items():
        for s in seeds:
            k = round(rate * n)
            out.append(_cell(tmp_path, method, train, ev, s, {"x": [1] * k + [0] * (n - k)}))
    return out


@pytest.mark.parametrize("narrow_blind, verdict, why", [(0.72, UNCLEAR, "misled by its prompts"),
                                                       (0.40, HOLDS, None),
                                                       (None, UNCLEAR, "no blind control for narrow")])
def test_a_baseline_claim_counts_only_above_the_baselines_blind_control(tmp_path, narrow_blind, verdict, why):
    rates = {("robomutual", "visual", "visual"): 0.8, ("robomutual", "visual", "text"): 0.7,
             ("robomutual", "visual", "blind"): 0.3, ("narrow", "visual", "text"): 0.45}
    if narrow_blind is not None:
        rates[("narrow", "visual", "blind")] = narrow_blind
    rows = check_claims(_method_cells(tmp_path, rates))
    beats = next(r for r in rows if r["claim"] == "beats the narrow encoder, trained on visual goals, prompted with text")
    assert beats["p_holm"] < 1e-3 and beats["verdict"] == verdict
    if why is None:
        assert beats["beats_baseline_blind"] and beats["baseline_blind_pc"] == pytest.approx(40.0)
    else:
        assert beats["measured_verdict"] == HOLDS and why in beats["test"]


@pytest.mark.parametrize("blind, verdict", [(0.55, UNCLEAR), (0.30, HOLDS)])
def test_the_other_claims_are_held_to_what_the_prompt_use_family_passes_on(tmp_path, blind, verdict):
    """Parallel gatekeeping: an ablation claim (not gated by the blind control itself) is decided at the level the
    prompt-use family passes on: none of it decided (visual prompts ~ blind), nothing else is decided."""
    rates = {("robomutual", "visual", "visual"): 0.6, ("robomutual", "visual", "text"): 0.6,
             ("robomutual", "visual", "blind"): blind, ("no_noise", "visual", "text"): 0.3}
    rows = {r["claim"]: r for r in check_claims(_method_cells(tmp_path, rates))}
    ablation = rows["(b) cosine noise beats no noise"]
    assert ablation["p_holm"] < 1e-4 and ablation["verdict"] == verdict
    held = sum(r["verdict"] == HOLDS for r in rows.values() if r["group"] == "0")
    assert ablation["adjustment"].endswith(f"at {0.05 * held / 2:.3g}")


def test_a_comparable_claim_can_conclude_not_comparable_after_adjustment(tmp_path):
    """30 points apart, far beyond the +-10 margin: 'does not hold' stands, its p the non-equivalence test's."""
    rates = {("robomutual", "visual", "visual"): 0.8, ("robomutual", "visual", "text"): 0.8,
             ("robomutual", "visual", "blind"): 0.2, ("delete", "visual", "text"): 0.5}
    rows = {r["claim"]: r for r in check_claims(_method_cells(tmp_path, rates))}
    comparable = rows["(a) centralize and delete are comparable"]
    assert comparable["verdict"] == FAILS and comparable["p"] < 1e-3 and comparable["p_holm"] < 0.05


def test_an_extension_re_evaluates_only_policies_the_folder_keeps(tmp_path):
    """Eight seeds at 4 episodes: re-evaluating their policies at more episodes is the cheapest extension where the
    folder holds all of them (every side's, every shared seed's); with one missing, or in an archive, only new seeds
    are offered."""
    seeds = tuple(range(8))
    results = _conditions(tmp_path, {("visual", "visual"): 0.75, ("visual", "text"): 0.75, ("visual", "blind"): 0.5},
                          seeds=seeds, n=4)
    every = {("ambiguous", "robomutual", "visual", s) for s in seeds}

    def extension(kept):
        rows = check_claims(results, kept)
        return next(r for r in rows if r["claim"].startswith("uses its prompt: trained on visual"))["extension"]

    assert extension(None) == extension(every)
    assert "re-evaluated" in extension(every)
    for kept in (set(), every - {("ambiguous", "robomutual", "visual", 3)}):
        assert "re-evaluated" not in extension(kept) and extension(kept).startswith("+")


def test_an_extension_needs_both_methods_policies_and_says_when_none_is_found(tmp_path):
    """Against a baseline, side b's policies count too: one of its seeds missing rules re-evaluation out. A claim
    that no extension can decide says so, naming the missing policies where they are why."""
    seeds = tuple(range(8))
    rates = {("robomutual", "visual", "visual"): 1.0, ("robomutual", "visual", "text"): 1.0,
             ("robomutual", "visual", "blind"): 0.25, ("no_collapse", "visual", "text"): 0.75,
             ("no_collapse", "visual", "blind"): 0.25}
    results = _method_cells(tmp_path, rates, seeds=seeds, n=4)
    ours = {("ambiguous", "robomutual", "visual", s) for s in seeds}
    theirs = {("ambiguous", "no_collapse", "visual", s) for s in seeds}

    def extension(kept, cells=results, start="beats raw embeddings (no collapse), trained on visual goals"):
        return next(r for r in check_claims(cells, kept) if r["claim"].startswith(start))["extension"]

    assert "re-evaluated" in extension(ours | theirs)
    assert "re-evaluated" not in extension(ours | theirs - {("ambiguous", "no_collapse", "visual", 5)})
    # an effect far below what 10 added seeds x 100 episodes can show: none found, the reason named
    (tmp_path / "tiny").mkdir()
    tiny = _conditions(tmp_path / "tiny", {("visual", "visual"): 0.51, ("visual", "text"): 0.51,
                                            ("visual", "blind"): 0.5}, n=200)
    start = "uses its prompt: trained on visual"
    assert extension(set(), tiny, start) == ("not within 10 added seeds x 100 episodes per task (not every kept "
                                              "seed's policy is in this folder to re-evaluate)")
    assert extension(None, tiny, start) == ("not within 10 added seeds x 100 episodes per task, the kept seeds "
                                             "re-evaluated or not")
