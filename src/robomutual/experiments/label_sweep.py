"""Success against the labelled fraction: a grid whose cells train on ``labelled:<fraction>`` of the demos' instructions
(and on ``visual``, 0%, and ``text``, 100%) answers how few instructions are enough for text prompts.

Three families of tests, each Holm-adjusted over the fractions at ALPHA, on the episodes ``claims.collect`` gathered:

- prompt use: at each fraction, text prompts and visual prompts beat the blind control (the gates of the others);
- text: for each fraction below 1, ``text(f) - 0.9 x text(100%)`` above 0 (the claims' ratio test, paired on the
  seeds and episodes the two share), counted only where text prompts beat blind at f;
- visual: for each fraction above 0, visual prompts comparable with the visual-only policy's (within +-10 points,
  TOST), counted only where visual prompts beat blind at f.

The answer is the smallest measured fraction from which the text claim holds at every larger measured fraction,
stated with the fractions it rests on.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from robomutual.experiments.claim_data import COMPARABLE_MARGIN, Claim, Episodes
from robomutual.experiments.claim_stats import HOLDS, UNCLEAR, holm
from robomutual.experiments.claims import check_claim
from robomutual.experiments.grid import LABELLED_PREFIX, labelled_fraction

TEXT_SHARE = 0.9  # the share of the fully labelled policy's text success the question asks for (issue 44)
ALPHA = 0.05
EVALS = ("text", "visual", "blind")  # first in the table and figure; then the other conditions measured (text:bank...)


def pct(fraction: float) -> str:
    """A fraction as a percentage that tells 0.1% from 0% and 2.5% from 2%."""
    return f"{100 * fraction:.3g}%"


def sweeps(episodes: dict[tuple[str, str, str, str], Episodes]) -> dict[tuple[str, str], dict[float, str]]:
    """(suite, method) -> {fraction: train} for each method with at least one ``labelled:`` cell (parse_grid refuses
    two trains of one method at the same fraction)."""
    out: dict[tuple[str, str], dict[float, str]] = {}
    for suite, method, train, _ in episodes:
        out.setdefault((suite, method), {})[labelled_fraction(train)] = train
    return {k: dict(sorted(v.items())) for k, v in out.items() if any(t.startswith(LABELLED_PREFIX) for t in v.values())}


def evals_of(episodes: dict, suite: str, method: str, trains: dict[float, str]) -> list[str]:
    """The conditions the sweep's policies were evaluated in: EVALS first, then the others (projected, wrong)."""
    measured = {ev for (s, m, train, ev) in episodes if s == suite and m == method and train in trains.values()}
    return [ev for ev in EVALS if ev in measured] + sorted(measured - set(EVALS))


def _adjust(rows: list[dict]) -> None:
    """Holm over the family's rows at ALPHA: a verdict stands only where its adjusted p is below it."""
    for row, adjusted in zip(rows, holm([r["p"] for r in rows]), strict=True):
        row["p_holm"] = adjusted
        if row["verdict"] != UNCLEAR and not adjusted < ALPHA:
            row["unadjusted_verdict"], row["verdict"] = row["verdict"], UNCLEAR


def prompt_use(episodes: dict, suite: str, method: str, trains: dict[float, str]) -> dict[tuple[float, str], dict]:
    """(fraction, text | visual) -> that policy's prompts against its blind control, Holm over all of them."""
    out = {}
    for (fraction, train), ev in itertools.product(trains.items(), ("text", "visual")):
        a, blind = (suite, method, train, ev), (suite, method, train, "blind")
        if a in episodes and blind in episodes:
            claim = Claim("labelled", f"{ev} prompts beat blind", (method, train, ev), (method, train, "blind"))
            out[(fraction, ev)] = {"fraction": fraction, **check_claim(claim, episodes[a], episodes[blind])}
    _adjust(list(out.values()))
    return out


def _gate(rows: list[dict], uses: dict[tuple[float, str], dict], ev: str) -> None:
    for row in rows:
        use = uses.get((row["fraction"], ev))
        row["prompt_use"] = use["verdict"] if use else "not evaluated"
        if row["verdict"] != UNCLEAR and row["prompt_use"] != HOLDS:
            row["ungated_verdict"], row["verdict"] = row["verdict"], UNCLEAR


def text_claims(episodes: dict, suite: str, method: str, trains: dict[float, str],
                uses: dict[tuple[float, str], dict] | None = None) -> list[dict]:
    """For each fraction below 1: text(f) >= 0.9 x text(100%), Holm over fractions, gated by text(f) > blind(f)."""
    uses = prompt_use(episodes, suite, method, trains) if uses is None else uses
    full = (suite, method, trains.get(1.0), "text")
    rows = []
    for fraction, train in trains.items():
        if fraction >= 1.0 or full not in episodes or (suite, method, train, "text") not in episodes:
            continue
        claim = Claim("labelled", f"text at {pct(fraction)} labelled reaches {TEXT_SHARE:g} x text at 100%",
                      (method, train, "text"), (method, trains[1.0], "text"), "ratio", TEXT_SHARE)
        rows.append({"fraction": fraction, **check_claim(claim, episodes[(suite, method, train, "text")], episodes[full])})
    _adjust(rows)
    _gate(rows, uses, "text")
    return rows


def visual_claims(episodes: dict, suite: str, method: str, trains: dict[float, str],
                  uses: dict[tuple[float, str], dict] | None = None) -> list[dict]:
    """For each fraction above 0: visual prompts comparable with the visual-only policy's (TOST), Holm over
    fractions, gated by visual(f) > blind(f)."""
    uses = prompt_use(episodes, suite, method, trains) if uses is None else uses
    base = (suite, method, trains.get(0.0), "visual")
    rows = []
    for fraction, train in trains.items():
        if fraction <= 0.0 or base not in episodes or (suite, method, train, "visual") not in episodes:
            continue
        claim = Claim("labelled", f"visual at {pct(fraction)} labelled and at 0% are comparable",
                      (method, train, "visual"), (method, trains[0.0], "visual"), "comparable")
        rows.append({"fraction": fraction, **check_claim(claim, episodes[(suite, method, train, "visual")],
                                                         episodes[base])})
    _adjust(rows)
    _gate(rows, uses, "visual")
    return rows


def smallest_fraction(rows: list[dict], fractions: list[float] | None = None) -> float | None:
    """The smallest fraction from which on the text claim holds at every larger one of ``fractions`` below 1 (default:
    the rows' own), a fraction without a row breaking the run as one that does not hold (None: at none)."""
    by_fraction = {r["fraction"]: r for r in rows}
    found = None
    for fraction in sorted((f for f in (fractions or by_fraction) if f < 1.0), reverse=True):
        if fraction not in by_fraction or by_fraction[fraction]["verdict"] != HOLDS:
            break
        found = fraction
    return found


def figure(intervals: dict, suite: str, method: str, trains: dict[float, str], evals: list[str], path: Path) -> None:
    """Success of each prompt modality against the labelled fraction, with the 95% intervals over seeds."""
    fractions = list(trains)
    x = np.arange(len(fractions))  # evenly spaced: the fractions span two orders of magnitude and include 0
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for ev, style in zip(evals, itertools.cycle(("o-", "s-", "x--", "^:", "v:", "d:", "P:")), strict=False):
        keys = [(suite, method, trains[f], ev) for f in fractions]
        have = [i for i, k in enumerate(keys) if k in intervals]
        means = np.array([intervals[keys[i]][0] for i in have])
        bounds = [intervals[keys[i]][1] or (intervals[keys[i]][0],) * 2 for i in have]  # one seed: no interval
        low, high = means - np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds]) - means
        label = "blind control" if ev == "blind" else f"{ev} prompts"
        ax.errorbar(x[have], means, yerr=[np.maximum(low, 0), np.maximum(high, 0)], fmt=style, capsize=3, label=label)
    full = (suite, method, trains.get(1.0), "text")
    if full in intervals:
        ax.axhline(TEXT_SHARE * intervals[full][0], color="grey", lw=0.8, ls=":",
                   label=f"{TEXT_SHARE:g} x text at 100%")
    ax.set_xticks(x, [pct(f) for f in fractions])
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


def _claim_cells(row: dict | None) -> tuple[str, str]:
    """A claim's statistic with its interval, and its verdict with what decided it, for the table."""
    if row is None:
        return "", ""
    lo, hi = row["ci95"]
    ci = f"{row['statistic']:+.1f} [{lo:+.1f}, {hi:+.1f}]" if not np.isnan(lo) else f"{row['statistic']:+.1f} (n/a)"
    why = f" ({row['p_holm']:.3g})" if not np.isnan(row["p_holm"]) else f" ({row['test']})"
    if row.get("ungated_verdict"):
        why += f"; {row['ungated_verdict']} before the blind gate ({row['prompt_use']})"
    return ci, f"{row['verdict']}{why}"


def _verdicts(rows: list[dict], fractions: list[float]) -> str:
    """Each fraction's verdict (and why it cannot tell, where it cannot), or that it was not measured."""
    by_fraction = {r["fraction"]: r for r in rows}

    def one(f: float) -> str:
        row = by_fraction.get(f)
        if row is None:
            return f"{pct(f)} not measured"
        if row["verdict"] != UNCLEAR:
            return f"{pct(f)} {row['verdict']}"
        why = (f"{row['ungated_verdict']} but the blind gate: {row['prompt_use']}" if row.get("ungated_verdict")
               else f"{row['unadjusted_verdict']} before Holm" if row.get("unadjusted_verdict") else row["test"])
        return f"{pct(f)} cannot tell ({why})"

    return "; ".join(one(f) for f in fractions)


def answer(texts: list[dict], visuals: list[dict], trains: dict[float, str], has_text: set[float]) -> str:
    """The plain answer to the sweep's two questions, saying what it rests on (and where it cannot answer yet).
    ``has_text``: the fractions whose policies were evaluated with text prompts."""
    partial = [f for f in trains if 0.0 <= f < 1.0]
    if 1.0 not in has_text:
        text = ("Not answered yet: the fully labelled policy (train = \"text\") has no text-prompt cells, the "
                "reference of the question.")
    elif not texts:
        text = "Not answered yet: no policy below 100% labelled has text-prompt cells beside the fully labelled one's."
    elif all(r["verdict"] == UNCLEAR for r in texts):
        text = (f"Not answered yet: no fraction's text claim is decided ({_verdicts(texts, partial)}).")
    else:
        smallest = smallest_fraction(texts, partial)
        text = (f"Text prompts reach {TEXT_SHARE:g} x the fully labelled policy's text success from {pct(smallest)} of "
                "the demos labelled on (the smallest fraction from which the claim holds at every larger one "
                f"measured; per fraction: {_verdicts(texts, partial)})." if smallest is not None else
                f"At no fraction below 100% is it shown that text prompts reach {TEXT_SHARE:g} x the fully labelled "
                f"policy's text success (per fraction: {_verdicts(texts, partial)}).")
    within = [v for v in visuals if 0.0 < v["fraction"] < 1.0]
    if 0.0 not in trains or not within:
        visual = "Whether visual prompts lose anything is not answered yet (no visual-only and partially labelled " \
                 "visual cells side by side)."
    else:
        kept = [pct(v["fraction"]) for v in within if v["verdict"] == HOLDS]
        visual = (f"Visual prompts are comparable (within {COMPARABLE_MARGIN:g} points) with the visual-only policy's at "
                  f"{', '.join(kept) or 'no partially labelled fraction'} (per fraction: "
                  f"{_verdicts(within, [f for f in partial if f > 0.0])}).")
    return f"**Answer.** {text} {visual}"


def section(episodes: dict, intervals: dict, root: Path) -> tuple[list[str], dict[str, str]]:
    """The report's markdown lines on every labelled sweep of the grid, and the figures it wrote (name -> file)."""
    lines: list[str] = []
    figures: dict[str, str] = {}
    for (suite, method), trains in sweeps(episodes).items():
        evals = evals_of(episodes, suite, method, trains)
        name = f"labelled_{suite}_{method}.png"
        figure(intervals, suite, method, trains, evals, root / name)
        figures[f"{suite} {method} labelled fraction"] = name
        uses = prompt_use(episodes, suite, method, trains)
        texts = text_claims(episodes, suite, method, trains, uses)
        visuals = visual_claims(episodes, suite, method, trains, uses)
        text_of, visual_of = {r["fraction"]: r for r in texts}, {r["fraction"]: r for r in visuals}
        lines += ["", f"## Labelled fraction: {suite}, {method}", "",
                  f"Success % [95% interval over seeds] against the share of demos that keep their instruction (0%: "
                  f"trained on visual goals only, 100%: on instructions only). Text claim: text(f) - {TEXT_SHARE:g} x "
                  f"text(100%) > 0, paired on the episodes both ran. Visual: visual(f) against visual(0%), comparable "
                  f"within +-{COMPARABLE_MARGIN:g} points (TOST, 90% interval). Each family Holm-adjusted over the "
                  f"fractions at {ALPHA:g} (p Holm in brackets), and counted only where that fraction's prompts beat "
                  "its blind control (also Holm-adjusted).", "",
                  f"| labelled | {' | '.join(evals)} | text / text at 100% | text claim [95%] | verdict | "
                  "visual - visual at 0% [90%] | verdict |", "|---|" + "---|" * (len(evals) + 5)]
        full = intervals.get((suite, method, trains.get(1.0), "text"))
        for fraction, train in trains.items():
            cells = [_interval(intervals, (suite, method, train, ev)) for ev in evals]
            share = (f"{intervals[(suite, method, train, 'text')][0] / full[0]:.2f}"
                     if full and full[0] > 0 and (suite, method, train, "text") in intervals else "")
            t_ci, t_verdict = _claim_cells(text_of.get(fraction))
            v_ci, v_verdict = _claim_cells(visual_of.get(fraction))
            lines.append(f"| {pct(fraction)} | {' | '.join(cells)} | {share} | {t_ci} | {t_verdict} | {v_ci} | "
                         f"{v_verdict} |")
        seeds = {ev: "/".join(str(len(episodes[(suite, method, t, ev)].seeds)) if (suite, method, t, ev) in episodes
                              else "-" for t in trains.values()) for ev in evals}
        has_text = {f for f, t in trains.items() if (suite, method, t, "text") in episodes}
        lines += ["", answer(texts, visuals, trains, has_text), "",
                  "Seeds per fraction (" + ", ".join(pct(f) for f in trains) + "): "
                  + "; ".join(f"{ev} {n}" for ev, n in seeds.items()) + ".",
                  "", f"![{suite} {method} labelled fraction]({name})"]
    return lines, figures
