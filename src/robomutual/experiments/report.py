"""``robomutual report <grid folder>``: markdown and PNG figures of a grid's finished cells.

Figures follow the paper's layout: ``main.png`` (figure 5: Robo-MUTUAL against its baselines per suite and per
train -> eval modality) and ``ablations.png`` (figure 7: collapse methods, noise types, corruption strength,
unseen paraphrases). Error bars are 95% t-intervals over seeds (``claims``), and the claims table says for
each of the paper's claims whether it holds, from the interval of its difference.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from robomutual.errors import InputError
from robomutual.experiments import label_sweep
from robomutual.experiments.aggregate import Aggregate, aggregate
from robomutual.experiments.claim_data import Episodes
from robomutual.experiments.claims import check_claims, collect, condition_intervals
from robomutual.experiments.grid import LABELLED_PREFIX
from robomutual.experiments.layout import (
    CELLS,
    EVAL_INFO,
    GRID_INFO,
    GRID_SOURCE,
    TIMING,
    finished_cells,
    kept_policies,
    read_result,
)
from robomutual.runs import RunConfig

CONDITIONS = ("visual->text", "visual->visual", "visual->paraphrase", "visual->blind", "text->visual", "text->text",
              "text->paraphrase", "text->blind")
MAIN_METHODS = ("robomutual", "narrow", "synthetic", "no_collapse")


def conditions_of(keys: Iterable[tuple[str, str, str, str]], suite: str) -> list[str]:
    """The suite's train->eval conditions in the report's order: CONDITIONS first, then the others measured (projected
    prompts, wrong controls) by train and eval. Partially labelled trains have their own section (label_sweep)."""
    measured = {f"{k[2]}->{k[3]}" for k in keys if k[0] == suite and not k[2].startswith(LABELLED_PREFIX)}
    return [c for c in CONDITIONS if c in measured] + sorted(measured - set(CONDITIONS))


@dataclass
class ReportConfig(RunConfig):
    # Short name for the run; part of the output folder's name.
    name: str = "report"
    # A grid folder of `robomutual experiment` (also accepted as the first positional argument).
    grid_dir: str | None = None


def load_results(root: Path) -> list[dict]:
    if not (root / CELLS).is_dir():
        raise InputError(f"{root} is not a grid folder of `robomutual experiment` (no {CELLS}/ in it)")
    results = []
    for cell_dir in finished_cells(root):
        result = read_result(cell_dir)
        # where the cell's episodes are now, wherever the folder was run from or moved to
        result["eval_info"] = str(cell_dir / EVAL_INFO)
        results.append(result)
    return results


def _bars(ax, x, aggs: dict, keys: list, width: float, label: str, intervals: dict) -> None:
    """Bars of the conditions ``keys`` (None: not measured) with their 95% intervals as error bars."""
    means = [aggs[k].mean if k in aggs else np.nan for k in keys]
    bounds = [intervals[k][1] if k in intervals and intervals[k][1] is not None else None for k in keys]
    # max(0, ...): a bound that equals the mean may differ from it in the last bit
    low = [max(0.0, means[i] - b[0]) if b else 0.0 for i, b in enumerate(bounds)]
    high = [max(0.0, b[1] - means[i]) if b else 0.0 for i, b in enumerate(bounds)]
    ax.bar(x, means, width, yerr=[low, high], capsize=3, label=label)


def _panel(ax, aggs: dict, suite: str, methods: list[tuple[str, str]], title: str, intervals: dict,
           reference: str | None = None) -> list[str]:
    """Bars of ``methods`` ((name, label) pairs) per condition they were measured in; the conditions drawn.

    With a ``reference`` (an ablation panel's Robo-MUTUAL), only the conditions another member was measured in
    are drawn: the reference alone in a condition is the main figure's bar again, not a comparison. A panel
    with nothing to draw is hidden.
    """
    present = [(m, label) for m, label in methods if any(k[0] == suite and k[1] == m for k in aggs)]
    compared = [m for m, _ in present if m != reference]
    conditions = [c for c in conditions_of(aggs, suite) if any((suite, m, *c.split("->")) in aggs for m in compared)]
    if not compared or not conditions:
        ax.set_visible(False)
        return []
    width = 0.8 / len(present)
    x = np.arange(len(conditions))
    for i, (m, label) in enumerate(present):
        _bars(ax, x + (i - (len(present) - 1) / 2) * width, aggs, [(suite, m, *c.split("->")) for c in conditions],
              width, label, intervals)
    ax.set_xticks(x, [c.replace("->", " -> ") for c in conditions], fontsize=8, rotation=15)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success % (95% interval)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)
    return conditions


def _ablation_panels(methods: set[str]) -> list[tuple[str, list[tuple[str, str]]]]:
    def by_prefix(prefix: str) -> list[str]:
        return sorted((m for m in methods if m.startswith(prefix)), key=lambda m: float(m[len(prefix):]))

    alphas = [("alpha_0.0", "alpha 0.0"), ("robomutual", "alpha 0.2 (default)")] + [
        (m, m.replace("_", " ")) for m in by_prefix("alpha_") if m != "alpha_0.0"]
    return [
        ("(a) collapse", [("robomutual", "centralize"), ("delete", "delete"), ("centralize_delete", "centralize+delete"),
                          ("no_collapse", "none (raw)")]),
        ("(b) noise", [("robomutual", "cosine, alpha 0.2"), ("no_noise", "no noise")]
         + [(m, "Gaussian std " + m.split("_", 1)[1]) for m in by_prefix("gaussian_")]),
        ("(c) corruption strength", alphas),
    ]


def write_figures(aggs: dict[tuple[str, str, str, str], Aggregate], out: Path, intervals: dict) -> dict[str, str]:
    suites = sorted({k[0] for k in aggs})
    methods = {k[1] for k in aggs}
    figures = {}
    fig, axes = plt.subplots(1, len(suites), figsize=(7 * len(suites), 4.2), squeeze=False)
    for ax, suite in zip(axes[0], suites, strict=True):
        _panel(ax, aggs, suite, [(m, m) for m in MAIN_METHODS], f"{suite}: Robo-MUTUAL vs baselines", intervals)
    fig.tight_layout()
    fig.savefig(out / "main.png", dpi=120)
    plt.close(fig)
    figures["main"] = "main.png"

    panels = _ablation_panels(methods)
    fig, axes = plt.subplots(len(suites), len(panels) + 1, figsize=(5.2 * (len(panels) + 1), 4.2 * len(suites)),
                             squeeze=False)
    for row, suite in zip(axes, suites, strict=True):
        for ax, (title, members) in zip(row, panels, strict=False):
            _panel(ax, aggs, suite, members, f"{suite} {title}", intervals, reference="robomutual")
        # (d) unseen paraphrases: the same policy prompted with its instructions vs paraphrases
        ax = row[-1]
        trains = [t for t in ("visual", "text") if (suite, "robomutual", t, "paraphrase") in aggs]
        if trains:
            x, width = np.arange(len(trains)), 0.38
            for i, ev in enumerate(("text", "paraphrase")):
                _bars(ax, x + (i - 0.5) * width, aggs, [(suite, "robomutual", t, ev) for t in trains], width,
                      f"eval {ev}", intervals)
            ax.set_xticks(x, [f"trained {t}" for t in trains], fontsize=8)
            ax.set_ylim(0, 105)
            ax.set_title(f"{suite} (d) unseen paraphrases", fontsize=10)
            ax.legend(fontsize=7)
        else:
            ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(out / "ablations.png", dpi=120)
    plt.close(fig)
    figures["ablations"] = "ablations.png"
    return figures


def _protocol_words(results: list[dict]) -> str:
    protocols = {r.get("protocol", "success_any") for r in results}
    words = {"success_any": "at any step", "success_last": "at the last step"}
    return " / ".join(words[p] for p in sorted(protocols))


def _fmt(a: Aggregate | None, interval: tuple | None) -> str:
    if a is None:
        return ""
    ci = f" [{interval[1][0]:.0f}, {interval[1][1]:.0f}]" if interval and interval[1] is not None else ""
    return f"{a.mean:.1f} ± {a.std:.1f}{ci} (n={a.n})"


def markdown(root: Path, results: list[dict], aggs: dict, figures: dict[str, str], intervals: dict,
             claims: list[dict], episodes: dict[tuple[str, str, str, str], Episodes],
             sweep_lines: list[str] = ()) -> str:
    sources = sorted((root / GRID_SOURCE).glob("*")) if (root / GRID_SOURCE).is_dir() else []
    timing_path = root / TIMING
    sessions = json.loads(timing_path.read_text())["sessions"] if timing_path.is_file() else []
    wall = sum(s["seconds"] for s in sessions)
    descriptions = {r["method"]: r["method_spec"]["description"] for r in results}
    grid_info = json.loads((root / GRID_INFO).read_text()) if (root / GRID_INFO).is_file() else {}
    total = grid_info.get("cells", "?")
    lines = [f"# Experiment `{grid_info.get('name', root.name)}`", "",
             f"{len(results)} of {total} cells finished; grid file: {', '.join(f'`{s.name}`' for s in sources) or 'unknown'}; "
             f"wall time over {len(sessions)} run(s) of the grid: {wall / 60:.1f} min.", "",
             f"Success: mean over tasks of the success rate {_protocol_words(results)}, then mean ± standard "
             "deviation over seeds [95% t-interval over seeds] (n = seeds).", ""]
    for suite in sorted({k[0] for k in aggs}):
        conditions = conditions_of(aggs, suite)
        lines += [f"## {suite}", "", "| method | " + " | ".join(c.replace("->", " -> ") for c in conditions) + " |",
                  "|---|" + "---|" * len(conditions)]
        for method in sorted({k[1] for k in aggs if k[0] == suite}, key=lambda m: (m not in MAIN_METHODS, m)):
            keys = [(suite, method, *c.split("->")) for c in conditions]
            row = [_fmt(aggs.get(k), intervals.get(k)) for k in keys]
            lines.append(f"| `{method}`: {descriptions.get(method, '')} | " + " | ".join(row) + " |")
        lines.append("")
    lines += [f"![{k}]({v})" for k, v in figures.items()]
    lines += ["", "## The paper's claims", "",
              "Each claim's statistic is a difference of success in points (a - b, a - 0.8 x b, or for a "
              "blind-normalised transfer (a - c) - 0.8 x (b - c), c the blind control). A seed is one replicate of "
              "the pipeline: the interval is a t-interval over the per-seed differences (paired on the seeds the "
              "sides share, on the episodes they all ran: same seed, task and initial state, and a % / b % / c % are "
              "on those episodes; else Welch), never narrower than the episodes' binomial noise allows. holds: the "
              "95% interval is above 0 (for `comparable`: its 90% interval, a TOST at 5%, within +-10 points); does "
              "not hold: wholly on the other side; cannot tell: otherwise, with fewer than 2 seeds, or (for claims a "
              "policy that ignores its prompt would pass) where the blind control does not show that side a's "
              "prompts are used. p: two-sided against 0 (comparable: TOST's), from the same t or z the interval "
              "uses (comparable: the nearer of its equivalence and non-equivalence tests). Verdicts are after "
              "multiplicity, all of them together at a family-wise error rate of 0.05 by parallel gatekeeping: first "
              "the \"uses its prompt\" claims (group 0) at 0.05, then all other claims (gated by their own prompt-use "
              "claim where they need it), then, where the grid has projected prompts, their prompt-use claims and "
              "their other claims, after the paper's so that they leave its verdicts as they are. Each family is "
              "adjusted by truncated Holm (gamma 0.5; the last by Holm) and passes its level on whole when all its "
              "claims were decided either way, else times 0.5 x the share decided; a verdict either way stands only where its adjusted p is below its family's level "
              "(else cannot tell, with the unadjusted verdict beside it); the p, Holm column names the family and "
              "level that decided. Pooled: the ablations' seed spread pooled over the family "
              "(claims 3 a-c against Robo-MUTUAL's visual -> text cells) by a two-way arm x seed model, so each "
              "ablation's interval has the family's degrees of freedom instead of its own (S - 1) unless its "
              "episodes' binomial floor is wider; it assumes the seeds spread alike for every arm; its verdicts are after Dunnett's many-to-one adjustment for the ablations that claim to be beaten and Holm's over the pooled equivalence tests. The test "
              "column gives each claim's per-seed differences and the effect its design (seeds, shared episodes, "
              "the grid's seed spread) detects with 80% power.", ""]
    if claims:
        lines += ["| suite | claim | a | b | a % | b % | statistic | interval (95%; comparable: 90%) | verdict | p | "
                  "p, Holm | pooled over the ablations | test | episodes |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for c in claims:
            lo, hi = c["ci95"]
            ci = "n/a" if np.isnan(lo) else f"[{lo:+.1f}, {hi:+.1f}]"
            measured = "".join(f" ({what}: {c[key]})" for key, what in (("unadjusted_verdict", "unadjusted"),
                                                                         ("measured_verdict", "before the gate"))
                               if key in c)
            kept = (f" (c: {c['c']} {c['c_pc']:.1f}%, kept {c['kept']:.2f})" if c.get("kept") is not None else "")
            p_raw = "n/a" if np.isnan(c["p"]) else f"{c['p']:.3g}"
            p_holm = ("n/a" if np.isnan(c.get("p_holm", float("nan")))
                      else f"{c['p_holm']:.3g} ({c['adjustment']})" if "adjustment" in c else f"{c['p_holm']:.3g}")
            lines.append(f"| {c['suite']} | {c['group']}. {c['claim']}{kept} | {c['a']} | {c['b']} | {c['a_pc']:.1f} | "
                         f"{c['b_pc']:.1f} | {c['measure']}: {c['statistic']:+.1f} | {ci} | "
                         f"**{c['verdict']}**{measured} | {p_raw} | {p_holm} | {_pooled(c)} | {_test(c)} | "
                         f"{' / '.join(str(e) for e in c['episodes'])} |")
        undecided = [c for c in claims if "design" in c]
        if undecided:
            lines += ["", "### What would decide the claims that cannot tell", "",
                      "For each, the cheapest seeds x episodes per task (per side) that would decide it, either way, for "
                      "an effect of its observed size with 80% power (a t-test over seeds at the level its family's Holm "
                      "adjustment first asks, its level / the tested claims in it; for comparable, the TOST's one-sided "
                      "tests at that level; the seeds' own spread estimated from this grid; one policy's training counted as 800 episodes; `robomutual.experiments.power`). "
                      "An estimate from the grid's own noise: a claim whose effect is really smaller needs more. "
                      "\"Added to this grid's seeds\": the cheapest new seeds (at one count of episodes per task) that "
                      "reach 80% power together with the seeds the claim shares now, kept at their episodes or their kept "
                      "policies re-evaluated at more episodes per task where that is cheaper (or that alone; a "
                      "re-evaluated cell runs all its episodes again, and needs the policies in the folder the report "
                      "reads: where any side's policy of a shared seed is missing, as in an archive, only new seeds are "
                      "offered), at the "
                      "level the claim's own p must reach for its family's adjustment to reject it, the other claims' "
                      "p as they are.", "",
                      "| suite | claim | statistic | design | added to this grid's seeds |", "|---|---|---|---|---|"]
            lines += [f"| {c['suite']} | {c['group']}. {c['claim']} | {c['statistic']:+.1f} | {c['design']} | "
                      f"{c.get('extension', '')} |" for c in undecided]
    else:
        lines.append("No claim of the paper has both of its sides in this grid.")
    lines += list(sweep_lines)  # a labelled-fraction sweep's table and answer (label_sweep), where the grid has one
    lines += _per_task_section(episodes)
    lines += ["", "## Cells", "", "Wall time per cell as it happened: training (shared by the cells of one policy, "
              "counted once per policy in the total) and evaluation, and the CPU the cell finished on (\"not recorded\": a "
              "cell from a version that did not record it).", "",
              "| cell | success % | episodes | delete k | train s | eval s | CPU | reproduce |",
              "|---|---|---|---|---|---|---|---|"]
    for r in sorted(results, key=lambda r: r["id"]):
        n_episodes = r.get("success_any", {}).get("n", "")
        lines.append(f"| {r['id']} | {r['pc_success']:.1f} | {n_episodes} | {r.get('delete_k_used', '')} | "
                     f"{r['train_seconds']:.0f} | {r['eval_seconds']:.0f} | "
                     f"{(r.get('environment') or {}).get('cpu', 'not recorded')} | `{r['command']}` |")
    trainings = training_seconds(results)
    lines += ["", f"Compute in these cells: {sum(trainings.values()) / 60:.1f} min of training ({len(trainings)} "
              f"policies), {sum(r['eval_seconds'] for r in results) / 60:.1f} min of evaluation."]
    lines += _sessions_table(sessions)
    return "\n".join(lines) + "\n"


def training_seconds(results: list[dict]) -> dict[tuple, float]:
    """Each policy's training time, once per policy: keyed by its training group (suite, method, train, seed), not
    by its checkpoint path, which differs between the cells of one policy imported from another grid's folder."""
    return {(r["suite"], r["method"], r["train"], r["seed"]): r["train_seconds"] for r in results}


def _pooled(claim: dict) -> str:
    pooled = claim.get("pooled")
    if pooled is None:
        return ""
    lo, hi = pooled["ci"]
    gated = " (blind control: prompt use not shown)" if pooled.get("gated") else ""
    dunnett = (f", Dunnett p {pooled['p_dunnett']:.3g}" if "p_dunnett" in pooled
               else f", Holm p {pooled['p_holm']:.3g}" if "p_holm" in pooled else "")
    if "unadjusted_verdict" in pooled:
        dunnett += f" (unadjusted: {pooled['unadjusted_verdict']})"
    how = "the episodes' binomial floor decides" if pooled.get("floor_decides") else f"df {pooled['df']}"
    return f"[{lo:+.1f}, {hi:+.1f}] ({how}): {pooled['verdict']}{gated}{dunnett}"


def _test(claim: dict) -> str:
    """How the claim was tested, with its per-seed differences and the effect its design detects at 80% power."""
    out = claim["test"]
    if claim.get("beats_baseline_blind"):
        out += f"; beats the baseline's blind control too ({claim['baseline_blind_pc']:.1f}%)"
    if claim.get("seed_differences"):
        out += "; per seed " + ", ".join(f"{d:+.1f}" for d in claim["seed_differences"])
    if claim.get("mde") is not None:
        out += f"; detects {claim['mde']:.1f} points at 80% power"
    return out


def _per_task_section(episodes: dict[tuple[str, str, str, str], Episodes]) -> list[str]:
    """Each condition's success per task, pooled over its seeds' episodes: which tasks make a difference."""
    lines = ["", "## Per task", "", "Success % per task, pooled over each condition's seeds (episodes per task: "
             "the seeds' sum)."]
    for suite in sorted({key[0] for key in episodes}):
        tasks = sorted({t for key, e in episodes.items() if key[0] == suite for t in e.tasks})
        lines += ["", f"### {suite}", "", f"| method / train / eval | seeds | {' | '.join(tasks)} |",
                  "|---|---|" + "---|" * len(tasks)]
        for (_, method, train, eval_), e in sorted((k, e) for k, e in episodes.items() if k[0] == suite):
            pooled = dict(zip(e.tasks, 100 * e.successes.sum(axis=0) / e.n.sum(axis=0), strict=True))
            cells = " | ".join(f"{pooled[t]:.0f}" if t in pooled else "" for t in tasks)
            lines.append(f"| {method} / {train} / {eval_} | {len(e.seeds)} | {cells} |")
    return lines


def _machine_words(machine: dict | None) -> str:
    if not machine:
        return "not recorded"
    gpus = ", ".join(machine.get("gpus") or []) or "no GPU"
    bf16 = "native bf16" if machine.get("native_bf16") else "no native bf16"
    return f"{machine.get('cpu', '?')}, {machine.get('cores', '?')} cores ({bf16}), {gpus}, torch {machine.get('torch', '?')}"


def _sessions_table(sessions: list[dict]) -> list[str]:
    """Each run of the grid with the machine it ran on: a resumed grid's cells come from several machines."""
    if not sessions:
        return []
    lines = ["", "## Runs of the grid", "", "Each run of `robomutual experiment` on this grid (an archive keeps them), "
             "with the machine its driver ran on (\"not recorded\": a run by a version that did not record it).", "",
             "| started | cells finished | min | machine |", "|---|---|---|---|"]
    for s in sorted(sessions, key=lambda s: s.get("started", "")):
        lines.append(f"| {s.get('started', '?')} | {s.get('cells_finished', '?')} of {s.get('cells', '?')} | "
                     f"{s['seconds'] / 60:.1f} | {_machine_words(s.get('machine'))} |")
    return lines


def write_report(root: str | Path) -> Path:
    root = Path(root)
    results = load_results(root)
    if not results:
        raise InputError(f"{root} has no finished cells yet (no cells/**/result.json)")
    aggs = aggregate(results)
    episodes = collect(results)  # every cell's eval_info.json, read once
    intervals = condition_intervals(episodes)
    claims = check_claims(episodes, kept_policies(root))  # an archive keeps no policy to re-evaluate
    figures = write_figures(aggs, root, intervals)
    sweep_lines, _ = label_sweep.section(episodes, intervals, root)
    (root / "results.json").write_text(json.dumps({
        "aggregates": [{**a.to_dict(), "ci95": intervals[k][1]} for k, a in aggs.items()],
        "claims": claims, "cells": results}, indent=2) + "\n")
    path = root / "report.md"
    path.write_text(markdown(root, results, aggs, figures, intervals, claims, episodes, sweep_lines))
    return path


def report(cfg: ReportConfig) -> Path:
    if not cfg.grid_dir:
        raise InputError("a grid folder is required: `robomutual report outputs/experiment/<grid name>`")
    path = write_report(cfg.grid_dir)
    print(f"report -> {path}")
    return path
