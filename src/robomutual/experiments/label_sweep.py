"""Success against the labelled fraction: a grid whose cells train on ``labelled:<fraction>`` of the demos' instructions
(and on ``visual``, 0%, and ``text``, 100%) answers how few instructions are enough for text prompts.

For each fraction f below 1 the text prompts are tested against the fully labelled policy's text success by the
claims' ratio test (``text(f) - 0.9 x text(100%)`` above 0, paired on the seeds and episodes they share), counted only
where the same policy's text prompts beat its blind control, with Holm's adjustment over the fractions tested; the
answer is the smallest fraction at which it holds. The visual prompts are compared with the visual-only policy's by
the claims' equivalence test (within +-10 points, TOST). Both read the episodes ``claims.collect`` gathered.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from robomutual.experiments.claim_data import COMPARABLE_MARGIN, Claim, Episodes
from robomutual.experiments.claim_stats import HOLDS, UNCLEAR, holm
from robomutual.experiments.claims import check_claim
from robomutual.experiments.grid import LABELLED_PREFIX

TEXT_SHARE = 0.9  # the share of the fully labelled policy's text success the question asks for (issue 44)
ALPHA = 0.05
EVALS = ("text", "visual", "blind")  # first in the table and figure; then the other conditions measured (text:bank...)


def labelled_fraction(train: str) -> float | None:
    """The share of demos that kept their instruction in a cell's ``train``: visual 0, text 1, labelled:<f> f."""
    if train == "visual":
        return 0.0
    if train == "text":
        return 1.0
    if train.startswith(LABELLED_PREFIX):
        return float(train[len(LABELLED_PREFIX):])
    return None


def sweeps(episodes: dict[tuple[str, str, str, str], Episodes]) -> dict[tuple[str, str], dict[float, str]]:
    """(suite, method) -> {fraction: train} for each method with at least one ``labelled:`` cell."""
    out: dict[tuple[str, str], dict[float, str]] = {}
    for suite, method, train, _ in episodes:
        fraction = labelled_fraction(train)
        if fraction is not None:
            out.setdefault((suite, method), {})[fraction] = train
    return {k: dict(sorted(v.items())) for k, v in out.items() if any(t.startswith(LABELLED_PREFIX) for t in v.values())}


def evals_of(episodes: dict, suite: str, method: str, trains: dict[float, str]) -> list[str]:
    """The conditions the sweep's policies were evaluated in: EVALS first, then the others (projected, wrong)."""
    measured = {ev for (s, m, train, ev) in episodes if s == suite and m == method and train in trains.values()}
    return [ev for ev in EVALS if ev in measured] + sorted(measured - set(EVALS))


def text_claims(episodes: dict, suite: str, method: str, trains: dict[float, str]) -> list[dict]:
    """For each fraction below 1: text(f) >= 0.9 x text(100%), gated by text(f) > blind(f), Holm over fractions."""
    full = (suite, method, trains.get(1.0), "text")
    rows = []
    for fraction, train in trains.items():
        if fraction >= 1.0 or full not in episodes or (suite, method, train, "text") not in episodes:
            continue
        claim = Claim("labelled", f"text at {fraction:.0%} labelled reaches {TEXT_SHARE:g} x text at 100%",
                      (method, train, "text"), (method, trains[1.0], "text"), "ratio", TEXT_SHARE)
        row = {"fraction": fraction, **check_claim(claim, episodes[(suite, method, train, "text")], episodes[full])}
        blind = (suite, method, train, "blind")
        if blind in episodes:
            use = check_claim(Claim("labelled", "text beats blind", (method, train, "text"), (method, train, "blind")),
                              episodes[(suite, method, train, "text")], episodes[blind])
            row["prompt_use"] = use["verdict"]
        else:
            row["prompt_use"] = "not evaluated"
        rows.append(row)
    for row, adjusted in zip(rows, holm([r["p"] for r in rows]), strict=True):
        row["p_holm"] = adjusted
        if row["verdict"] != UNCLEAR and not adjusted < ALPHA:
            row["unadjusted_verdict"], row["verdict"] = row["verdict"], UNCLEAR
        if row["verdict"] != UNCLEAR and row["prompt_use"] != HOLDS:
            row["ungated_verdict"], row["verdict"] = row["verdict"], UNCLEAR
    return rows


def visual_claims(episodes: dict, suite: str, method: str, trains: dict[float, str]) -> list[dict]:
    """For each fraction above 0: the visual prompts' success against the visual-only policy's (comparable, TOST)."""
    base = (suite, method, trains.get(0.0), "visual")
    rows = []
    for fraction, train in trains.items():
        if fraction <= 0.0 or base not in episodes or (suite, method, train, "visual") not in episodes:
            continue
        claim = Claim("labelled", f"visual at {fraction:.0%} labelled and at 0% are comparable",
                      (method, train, "visual"), (method, trains[0.0], "visual"), "comparable")
        rows.append({"fraction": fraction, **check_claim(claim, episodes[(suite, method, train, "visual")],
                                                         episodes[base])})
    return rows


def smallest_fraction(rows: list[dict]) -> float | None:
    """The smallest fraction from which on the text claim holds at every fraction tested (None: at none)."""
    found = None
    for row in sorted(rows, key=lambda r: -r["fraction"]):
        if row["verdict"] != HOLDS:
            break
        found = row["fraction"]
    return found


def figure(episodes: dict, intervals: dict, suite: str, method: str, trains: dict[float, str], path: Path) -> None:
    """Success of each prompt modality against the labelled fraction, with the 95% intervals over seeds."""
    fractions = list(trains)
    x = np.arange(len(fractions))  # evenly spaced: the fractions span two orders of magnitude and include 0
    fig, ax = plt.subplots(figsize=(6, 3.6))
    styles = ("o-", "s-", "x--", "^:", "v:", "d:", "P:")
    for ev, style in zip(evals_of(episodes, suite, method, trains), styles, strict=False):
        keys = [(suite, method, trains[f], ev) for f in fractions]
        have = [i for i, k in enumerate(keys) if k in intervals]
        if not have:
            continue
        means = np.array([intervals[keys[i]][0] for i in have])
        lows = np.array([intervals[keys[i]][1][0] if intervals[keys[i]][1] else intervals[keys[i]][0] for i in have])
        highs = np.array([intervals[keys[i]][1][1] if intervals[keys[i]][1] else intervals[keys[i]][0] for i in have])
        label = "blind control" if ev == "blind" else f"{ev} prompts"
        ax.errorbar(x[have], means, yerr=[means - lows, highs - means], fmt=style, capsize=3, label=label)
    full = (suite, method, trains.get(1.0), "text")
    if full in intervals:
        ax.axhline(TEXT_SHARE * intervals[full][0], color="grey", lw=0.8, ls=":",
                   label=f"{TEXT_SHARE:g} x text at 100%")
    ax.set_xticks(x, [f"{f:.0%}" for f in fractions])
    ax.set_xlabel("demos that keep their instruction")
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    ax.set_title(f"{suite}, {method}: partially labelled training")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _interval(intervals: dict, key: tuple) -> str:
    if key not in intervals:
        return ""
    mean, ci = intervals[key]
    return f"{mean:.1f}" + (f" [{ci[0]:.0f}, {ci[1]:.0f}]" if ci else "")


def section(episodes: dict, intervals: dict, root: Path) -> tuple[list[str], dict[str, str]]:
    """The report's markdown lines on every labelled sweep of the grid, and the figures it wrote (name -> file)."""
    lines: list[str] = []
    figures: dict[str, str] = {}
    for (suite, method), trains in sweeps(episodes).items():
        name = f"labelled_{suite}_{method}.png"
        figure(episodes, intervals, suite, method, trains, root / name)
        figures[f"{suite} {method} labelled fraction"] = name
        texts = {r["fraction"]: r for r in text_claims(episodes, suite, method, trains)}
        visuals = {r["fraction"]: r for r in visual_claims(episodes, suite, method, trains)}
        evals = evals_of(episodes, suite, method, trains)
        lines += ["", f"## Labelled fraction: {suite}, {method}", "",
                  f"Success % [95% interval over seeds] against the share of demos that keep their instruction (0%: "
                  f"trained on visual goals only, 100%: on instructions only). Text claim: text(f) - {TEXT_SHARE:g} x "
                  f"text(100%) > 0, paired, Holm over the fractions at {ALPHA:g}, counted only where text prompts beat "
                  f"the blind control. Visual: visual(f) against visual(0%), comparable within +-{COMPARABLE_MARGIN:g} "
                  "points (TOST, 90% interval).", "",
                  f"| labelled | {' | '.join(evals)} | text / text at 100% | text claim [95%] | verdict (p Holm) | "
                  "visual - visual at 0% [90%] | verdict |", "|---|" + "---|" * (len(evals) + 5)]
        full = intervals.get((suite, method, trains.get(1.0), "text"))
        for fraction, train in trains.items():
            cells = [_interval(intervals, (suite, method, train, ev)) for ev in evals]
            share = (f"{intervals[(suite, method, train, 'text')][0] / full[0]:.2f}"
                     if full and full[0] > 0 and (suite, method, train, "text") in intervals else "")
            t, v = texts.get(fraction), visuals.get(fraction)
            t_ci = f"{t['statistic']:+.1f} [{t['ci95'][0]:+.1f}, {t['ci95'][1]:+.1f}]" if t and t["ci95"][0] == t["ci95"][0] else ""
            t_verdict = (f"{t['verdict']} ({t['p_holm']:.3g})" + (f", blind gate: {t['prompt_use']}"
                         if t["prompt_use"] != HOLDS else "") if t else "")
            v_ci = f"{v['statistic']:+.1f} [{v['ci95'][0]:+.1f}, {v['ci95'][1]:+.1f}]" if v and v["ci95"][0] == v["ci95"][0] else ""
            lines.append(f"| {fraction:.0%} | {' | '.join(cells)} | {share} | {t_ci} | {t_verdict} | {v_ci} | "
                         f"{v['verdict'] if v else ''} |")
        smallest = smallest_fraction(list(texts.values()))
        lost = [f"{f:.0%}" for f, v in visuals.items() if v["verdict"] != HOLDS]
        lines += ["", "**Answer.** " + (
            f"Text prompts reach {TEXT_SHARE:g} x the fully labelled policy's text success from {smallest:.0%} of the "
            "demos labelled on (the smallest fraction from which the claim holds at every larger one tested)."
            if smallest is not None else
            f"At no fraction below 100% does the test show text prompts reaching {TEXT_SHARE:g} x the fully labelled "
            "policy's text success.") + " " + (
            "The visual prompts are comparable with the visual-only policy's at every fraction."
            if not lost else
            f"The visual prompts are not shown comparable with the visual-only policy's at {', '.join(lost)} "
            "(see the verdicts: does not hold is a loss or gain beyond the margin, cannot tell is undecided)."),
            "", f"![{suite} {method} labelled fraction]({name})"]
    return lines, figures
