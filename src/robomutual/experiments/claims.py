"""The paper's claims, tested on a grid's episodes: holds / does not hold / cannot tell, with an interval.

Each claim compares two conditions (method, train modality, eval modality) of one suite. Its statistic is a
difference of success rates in percentage points: ``a - b`` ("a beats b"), ``a - factor * b`` ("a reaches
``factor`` x b", e.g. cross-modal success >= 0.8 x same-modal), or ``a - b`` against a margin ("a and b are
comparable"). A seed is one replicate of the whole pipeline (it fixes a policy's initialisation, data order and
evaluation episodes), so the test is on the per-seed values:

- on the seeds both sides share (at least 2): only the episodes both sides evaluated (the same seed, task and
  initial state: an arm with 6 episodes per task is compared with the first 6 of an arm with 10), the per-seed
  differences d_s on them, interval mean(d) +- t(S-1) sd(d)/sqrt(S) (paired); the sides' success rates shown beside
  the claim are on those shared episodes too. Otherwise Welch's interval on the two sides' per-seed values;
- never narrower than the episodes alone allow: the half-width is at least z x the standard error that the
  binomial noise of each seed's episodes gives (a seed's value is its mean over tasks of per-task rates; a task's
  rate enters that variance as (k + 1) / (n + 2), so a task at 0% or 100% is not taken as noiseless).

"Comparable" is an equivalence test (two one-sided tests at 5%, TOST): the 90% interval must lie inside the margin.

With 3 seeds t(2) = 4.3: only differences that are large against the seeds' spread are called, which is the point
(a percentile bootstrap over 3 seeds behaves like a z-interval and calls about 1 in 5 null differences). Verdicts:
"holds" when the interval lies on the claim's side of zero (inside the margin for "comparable"), "does not hold"
when it lies wholly on the other side, "cannot tell" otherwise, and always with fewer than 2 seeds per side.
Each claim also has a p-value and a Holm-adjusted one, and a verdict stands only where its adjusted p is below
its family's level (``check_claims``: the "uses its prompt" claims first, then the others, by parallel
gatekeeping); otherwise it is "cannot tell", with the unadjusted verdict kept beside it.

Claims that a policy ignoring its prompt would pass (transfer: cross ~ same-modal; paraphrases ~ instructions;
"comparable" ablations, blind-normalised transfer) count only where the blind control shows the policy uses the
prompts of the claim's side a: the "uses its prompt" claim for that train and eval modality (a cross-modal claim
needs cross-modal prompts to beat the blind control) must hold, else they are "cannot tell" with the reason.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.stats import t as student_t

from robomutual.experiments.claim_data import (  # noqa: F401 (Condition, COMPARABLE_MARGIN: re-exported for readers)
    COMPARABLE_MARGIN,
    Claim,
    Condition,
    Episodes,
    shared_seeds,
)
from robomutual.experiments.claim_stats import (
    FAILS,
    HOLDS,
    UNCLEAR,
    Z95,
    comparable_p,
    contrast_interval,
    difference_interval,
    gatekeeping_share,
    holm,
    pool_family,
    truncated_holm,
    truncated_holm_threshold,
    verdict_of,
)
from robomutual.experiments.power import cheapest_design, cheapest_extension, minimum_detectable_effect


def _cross(method: str, other: str, text: str) -> list[Claim]:
    return [Claim("2", f"{text}, trained on visual goals, prompted with text", (method, "visual", "text"),
                  (other, "visual", "text")),
            Claim("2", f"{text}, trained on text, prompted with visual goals", (method, "text", "visual"),
                  (other, "text", "visual"))]


def projection_claims() -> list[Claim]:
    """Robo-MUTUAL's cross-modal prompts projected onto its training goals (a grid's ``<prompt>:bank`` and
    ``<prompt>:paired`` cells, robomutual.policy.goal_bank) beside the paper's claims on the prompt as it is: their
    prompt use (the blind gate of the others), transfer at 0.8 x the same-modal prompts, and against the prompt as it
    is. Claims whose cells a grid lacks are left out, as every claim's."""
    claims = []
    for mode in ("bank", "paired"):
        for train, cross, same in (("visual", "text", "visual"), ("text", "visual", "text")):
            trained = "visual goals" if train == "visual" else "text"
            prompts = f"{cross} prompts" if cross == "visual" else "text prompts"
            projected = ("robomutual", train, f"{cross}:{mode}")
            claims += [
                Claim("0", f"uses its prompt across modalities, projected ({mode}): trained on {trained}, projected "
                      f"{prompts} beat the blind control", projected, ("robomutual", train, "blind")),
                Claim("1", f"transfers with projection ({mode}): trained on {trained}, projected {prompts} reach 0.8 x "
                      f"{same} prompts", projected, ("robomutual", train, same), "ratio", 0.8),
                Claim("4", f"projection ({mode}) beats the prompt as it is: trained on {trained}, {prompts}", projected,
                      ("robomutual", train, cross)),
            ]
    return claims


def paper_claims(methods: set[str]) -> list[Claim]:
    """Every claim of the paper a grid with these methods can test (gaussian_* / alpha_* by their names)."""
    claims = [
        Claim("0", "uses its prompt: trained on visual goals, visual prompts beat the blind control",
              ("robomutual", "visual", "visual"), ("robomutual", "visual", "blind")),
        Claim("0", "uses its prompt: trained on text, text prompts beat the blind control",
              ("robomutual", "text", "text"), ("robomutual", "text", "blind")),
        Claim("0", "uses its prompt across modalities: trained on visual goals, text prompts beat the blind control",
              ("robomutual", "visual", "text"), ("robomutual", "visual", "blind")),
        Claim("0", "uses its prompt across modalities: trained on text, visual prompts beat the blind control",
              ("robomutual", "text", "visual"), ("robomutual", "text", "blind")),
        Claim("1", "transfers: trained on visual goals, text prompts reach 0.8 x visual prompts",
              ("robomutual", "visual", "text"), ("robomutual", "visual", "visual"), "ratio", 0.8),
        Claim("1", "transfers: trained on text, visual prompts reach 0.8 x text prompts",
              ("robomutual", "text", "visual"), ("robomutual", "text", "text"), "ratio", 0.8),
        Claim("1", "transfers, blind-normalised: trained on visual goals, text prompts keep 0.8 of what visual prompts "
              "gain over the blind control", ("robomutual", "visual", "text"), ("robomutual", "visual", "visual"),
              "kept", 0.8, ("robomutual", "visual", "blind")),
        Claim("1", "transfers, blind-normalised: trained on text, visual prompts keep 0.8 of what text prompts gain "
              "over the blind control", ("robomutual", "text", "visual"), ("robomutual", "text", "text"), "kept", 0.8,
              ("robomutual", "text", "blind")),
        *_cross("robomutual", "no_collapse", "beats raw embeddings (no collapse)"),
        *_cross("robomutual", "narrow", "beats the narrow encoder"),
        Claim("2", "beats the synthetic-caption baseline (prompted with the real text)",
              ("robomutual", "visual", "text"), ("synthetic", "text", "text")),
        Claim("3", "(a) centralize and delete are comparable", ("robomutual", "visual", "text"),
              ("delete", "visual", "text"), "comparable"),
        Claim("3", "(a) centralize and centralize+delete are comparable", ("robomutual", "visual", "text"),
              ("centralize_delete", "visual", "text"), "comparable"),
        Claim("3", "(b) cosine noise beats no noise", ("robomutual", "visual", "text"), ("no_noise", "visual", "text")),
    ]
    for m in sorted(m for m in methods if m.startswith("gaussian_")):
        claims.append(Claim("3", f"(b) cosine noise beats Gaussian noise std {m.split('_', 1)[1]}",
                            ("robomutual", "visual", "text"), (m, "visual", "text")))
    for m in sorted(m for m in methods if m.startswith("alpha_")):
        claims.append(Claim("3", f"(c) alpha 0.2 and alpha {m.split('_', 1)[1]} are comparable",
                            ("robomutual", "visual", "text"), (m, "visual", "text"), "comparable"))
    for train in ("visual", "text"):
        claims.append(Claim("3", f"(d) unseen paraphrases reach 0.8 x the instructions (trained on {train})",
                            ("robomutual", train, "paraphrase"), ("robomutual", train, "text"), "ratio", 0.8))
    return claims


def cell_outcomes(result: dict) -> dict[str, dict[int, bool]]:
    """task -> {initial-state seed: success} of one cell, under the cell's success protocol (any / last step).
    The initial state is the episode's recorded ``seed`` (``eval_seed`` of the cell's seed, the task and the episode
    index), else its index: arms of one seed and task ran the same initial state at the same index."""
    info = json.loads(Path(result["eval_info"]).read_text())  # load_results makes it absolute
    key = result.get("protocol", "success_any")
    out: dict[str, dict[int, bool]] = {}
    for episode in info["per_episode"]:
        state = int(episode.get("seed", episode["episode"]))
        task = out.setdefault(episode["task"], {})
        if state in task:
            raise ValueError(f"{result['eval_info']}: task {episode['task']!r} has two episodes of initial state {state}")
        task[state] = bool(episode[key])
    return dict(sorted(out.items()))


def collect(results: list[dict]) -> dict[tuple[str, str, str, str], Episodes]:
    """(suite, method, train, eval) -> its episodes over seeds, from the cells' evaluation files."""
    grouped: dict[tuple[str, str, str, str], dict[int, dict[str, dict[int, bool]]]] = {}
    for r in results:
        grouped.setdefault((r["suite"], r["method"], r["train"], r["eval"]), {})[int(r["seed"])] = cell_outcomes(r)
    out = {}
    for key, by_seed in grouped.items():
        seeds = sorted(by_seed)
        tasks = sorted(set().union(*(set(v) for v in by_seed.values())))
        missing = [(s, t) for s in seeds for t in tasks if t not in by_seed[s]]
        if missing:
            raise ValueError(f"{key}: seeds evaluated different tasks (missing {missing[:3]})")
        n = np.array([[len(by_seed[s][t]) for t in tasks] for s in seeds], dtype=float)
        k = np.array([[sum(by_seed[s][t].values()) for t in tasks] for s in seeds], dtype=float)
        out[key] = Episodes(seeds, tasks, n, k, [by_seed[s] for s in seeds])
    return out



def check_claim(claim: Claim, *sides: Episodes) -> dict:
    """The claim's verdict on its sides (a, b, and c for a kept-fraction claim); ``ci95`` is the 95% interval (the
    90% one for "comparable", its TOST at 5%). ``p``: two-sided against 0, or TOST's p against the margin."""
    if len(sides) != len(claim.weights()):
        raise ValueError(f"claim {claim.text!r} compares {len(claim.weights())} conditions, got {len(sides)}")
    level = 0.90 if claim.kind == "comparable" else 0.95
    out = contrast_interval(list(sides), claim.weights(), level)
    m, f = COMPARABLE_MARGIN, claim.factor
    measure = {"greater": "a - b", "ratio": f"a - {f:g} x b", "kept": f"(a - c) - {f:g} x (b - c)",
               "comparable": f"a - b, comparable within +-{m:g}"}[claim.kind]
    p_value = out["p"]
    if out["interval"] is None:
        lo = hi = float("nan")
        verdict, reason = UNCLEAR, out["how"]
    else:
        lo, hi = out["interval"]
        verdict = verdict_of(claim.kind, lo, hi)
        if claim.kind == "comparable":
            dist, se = out["p_of"]
            stat = out["statistic"]
            p_value = comparable_p(stat, se, dist)
        reason = out["how"]
    a_pc, b_pc = out["pcs"][0], out["pcs"][1]
    ratio = a_pc / b_pc if b_pc > 0 else None
    result = {"_paired": out.get("paired"),
              "group": claim.group, "claim": claim.text, "a": "/".join(claim.a), "b": "/".join(claim.b),
              "a_pc": a_pc, "b_pc": b_pc, "ratio": ratio, "measure": measure,
              "statistic": out["statistic"], "ci95": [lo, hi], "level": level, "p": p_value,
              "verdict": verdict, "test": reason, "seeds": [len(e.seeds) for e in sides], "episodes": out["episodes"]}
    if claim.c is not None:
        c_pc = out["pcs"][2]
        result.update({"c": "/".join(claim.c), "c_pc": c_pc,
                       "kept": (a_pc - c_pc) / (b_pc - c_pc) if b_pc != c_pc else None})
    return result


def _gate(claim: Claim, result: dict, prompt_use: dict[tuple[str, str], dict]) -> dict:
    """A claim a prompt-ignoring policy could pass counts only where the blind control says the prompt is used, for
    the prompts of its side a: a cross-modal claim needs cross-modal prompts to beat the blind control."""
    if not claim.needs_prompt_use or result["verdict"] == UNCLEAR:
        return result
    train, ev = claim.gate
    control = prompt_use.get((train, ev))
    if control is None:
        why = f"no blind control for {ev} prompts of policies trained on {train} (add eval = \"blind\" cells)"
    elif control["verdict"] != HOLDS:
        why = f"the blind control does not show that {ev} prompts of policies trained on {train} are used"
    else:
        return result
    return {**result, "verdict": UNCLEAR, "measured_verdict": result["verdict"], "test": f"{result['test']}; {why}"}


def _gate_baseline(claim: Claim, result: dict, prompt_use: dict[tuple[str, str], dict],
                   baseline_blind: Episodes | None, a: Episodes) -> dict:
    """A "beats the baseline" claim (group 2) counts only where the win comes from Robo-MUTUAL's prompts: its own
    prompt-use claim holds (after adjustment), and it also beats the baseline's blind control (a baseline misled by
    its prompts, below what it does with none, would otherwise make the win look larger than the method is)."""
    if claim.group != "2" or result["verdict"] != HOLDS:
        return result
    train, ev = claim.gate
    own = prompt_use.get((train, ev))
    b_method, b_train = claim.b[0], claim.b[1]
    vs_blind = None
    if own is None:
        why = f"no blind control for {ev} prompts of policies trained on {train} (add eval = \"blind\" cells)"
    elif own["verdict"] != HOLDS:
        why = f"the blind control does not show that {ev} prompts of policies trained on {train} are used"
    elif baseline_blind is None:
        why = (f"no blind control for {b_method} trained on {b_train} (add eval = \"blind\" cells): a baseline misled "
               "by its prompts would make the win look larger")
    else:
        vs_blind = difference_interval(a, baseline_blind)
        if vs_blind["interval"] is None:
            why = f"{b_method}/{b_train}/blind shares fewer than 2 seeds with {'/'.join(claim.a)}: not compared"
        elif vs_blind["interval"][0] > 0:
            return {**result, "baseline_blind_pc": vs_blind["b_pc"], "beats_baseline_blind": True}
        else:
            why = (f"{'/'.join(claim.a)} is not shown to beat {b_method}/{b_train}/blind ({vs_blind['a_pc']:.1f} vs "
                   f"{vs_blind['b_pc']:.1f}%): the win may come from a baseline misled by its prompts")
    out = {**result, "verdict": UNCLEAR, "measured_verdict": result["verdict"], "test": f"{result['test']}; {why}"}
    if vs_blind is not None:
        out.update(baseline_blind_pc=vs_blind["b_pc"], beats_baseline_blind=False)
    return out


def _collected(results: list[dict] | dict) -> dict[tuple[str, str, str, str], Episodes]:
    """Cell results, or what ``collect`` made of them already (a report reads every cell's episodes once)."""
    return results if isinstance(results, dict) else collect(results)


ALPHA = 0.05  # the family-wise error rate of all verdicts together (see check_claims: parallel gatekeeping)


def _adjust(row: dict, p_adjusted: float, family: str, alpha: float) -> None:
    """A verdict either way stands only when the family's adjusted p is below ``alpha``; else "cannot tell", with
    the unadjusted verdict kept. Records which adjustment decided (``adjustment``)."""
    row["adjustment"] = f"{family} at {alpha:.3g}"
    if row["verdict"] in (HOLDS, FAILS) and not p_adjusted < alpha:
        row["unadjusted_verdict"] = row["verdict"]
        row["verdict"] = UNCLEAR
        row["test"] += f"; {row['unadjusted_verdict']} unadjusted, but {family} gives p {p_adjusted:.3g} >= {alpha:.3g}"


def _adjust_pooled(members: list[tuple[dict, str]], alpha: float = ALPHA) -> None:
    """The pooled ablation family's verdicts after multiplicity, at ``alpha``: Dunnett's many-to-one p for the
    "beats" claims, Holm over the pooled comparable p-values (``comparable_p``) for the "comparable" ones."""
    beats = [r for r, k in members if k == "greater" and "p_dunnett" in r["pooled"]]
    comparable = [r for r, k in members if k == "comparable"]
    for row in beats:
        pooled = row["pooled"]
        pooled["adjustment"] = f"Dunnett over {len(beats)} pooled ablations at {alpha:.3g}"
        if pooled["verdict"] in (HOLDS, FAILS) and not pooled["p_dunnett"] < alpha:
            pooled["unadjusted_verdict"], pooled["verdict"] = pooled["verdict"], UNCLEAR
    for row, adjusted in zip(comparable, holm([r["pooled"]["p_tost"] for r in comparable]), strict=True):
        pooled = row["pooled"]
        pooled["p_holm"] = adjusted
        pooled["adjustment"] = f"Holm over {len(comparable)} pooled comparable tests at {alpha:.3g}"
        if pooled["verdict"] in (HOLDS, FAILS) and not adjusted < alpha:
            pooled["unadjusted_verdict"], pooled["verdict"] = pooled["verdict"], UNCLEAR


def _tested(family: list[int], rows: list[dict]) -> int:
    """How many claims of a family have a p-value (Holm's count: claims without an interval are not tested)."""
    return sum(not np.isnan(rows[i]["p"]) for i in family)


# The families of claims, decided in this order by parallel gatekeeping (see check_claims): the paper's prompt-use
# claims, its other claims, then projection's prompt-use claims and its other claims. Projection comes after the
# paper's claims, so that adding projected cells to a grid leaves the paper's verdicts as they were.
FAMILIES = ("prompt-use", "other", "projected prompt-use", "projection")
# Truncation of the Holm adjustment in every family but the last: what lets a family pass part of its level on
# after a partial rejection with the family-wise error still at ALPHA (claim_stats.truncated_holm)
GATEKEEPING_GAMMA = 0.5


def _family(claim: Claim, projected: bool) -> str:
    return FAMILIES[2 * projected + (claim.group != "0")]


def check_claims(results: list[dict] | dict,
                 kept_policies: set[tuple[str, str, str, int]] | None = None) -> list[dict]:
    """Every claim whose sides were measured (the paper's, ``paper_claims``, and projection's, ``projection_claims``),
    per suite, after multiplicity, with the family-wise error rate of all verdicts together at ALPHA (parallel
    gatekeeping, Dmitrienko et al.): the families of FAMILIES in turn, each adjusted among its claims by truncated
    Holm (GATEKEEPING_GAMMA; the last family by plain Holm) at a level that starts at ALPHA and is passed on whole
    when every claim of the family was decided either way (its null hypothesis rejected), else times
    (1 - gamma) x the share decided (none decided: nothing after it is decided); a claim a prompt-ignoring policy could pass also needs its own "uses its prompt" claim to have held
    (the blind gate, above). A verdict either way needs its adjusted p below its family's level (``adjustment``
    names both). The pooled ablation family (claims 3 a-c) is held to the paper's second family's level: Dunnett's
    many-to-one p for its "beats" claims, Holm for its "comparable" ones. ``results``: the cells' results, or
    ``collect`` of them. ``kept_policies``: the (suite, method, train, seed) policies at hand
    (``layout.kept_policies``); an undecided claim's extension re-evaluates its shared seeds only where every side's
    policy of every one of them is kept (None: all are)."""
    episodes = _collected(results)
    out = []
    for suite in sorted({k[0] for k in episodes}):
        methods = {k[1] for k in episodes if k[0] == suite}
        rows, used, used_sides, family_of = [], [], [], []
        candidates = [(c, False) for c in paper_claims(methods)] + [(c, True) for c in projection_claims()]
        for claim, projected in candidates:
            conditions = [claim.a, claim.b] + ([claim.c] if claim.c is not None else [])
            sides = [episodes.get((suite, *c)) for c in conditions]
            if any(s is None for s in sides):
                continue
            rows.append({"suite": suite, **check_claim(claim, *sides)})
            used.append(claim)
            used_sides.append(sides)
            family_of.append(_family(claim, projected))
        families = {name: [i for i, f in enumerate(family_of) if f == name] for name in FAMILIES}
        last = [name for name in FAMILIES if families[name]][-1:]  # plain Holm there: it passes nothing on
        prompt_use: dict[tuple[str, str], dict] = {}
        levels, level = {}, ALPHA
        for name in FAMILIES:
            family = families[name]
            levels[name] = level
            gamma = 1.0 if name in last else GATEKEEPING_GAMMA
            adjusted = truncated_holm([rows[i]["p"] for i in family], gamma)
            for i, p_adjusted in zip(family, adjusted, strict=True):
                if not name.endswith("prompt-use"):  # the gates first: their reason says more than the adjustment's
                    claim = used[i]
                    rows[i] = _gate(claim, rows[i], prompt_use)
                    rows[i] = _gate_baseline(claim, rows[i], prompt_use,
                                             episodes.get((suite, claim.b[0], claim.b[1], "blind")), used_sides[i][0])
                rows[i]["p_holm"] = p_adjusted
                how = "Holm" if gamma == 1.0 else f"truncated Holm (gamma {gamma:g})"
                _adjust(rows[i], p_adjusted, f"{how} over the {_tested(family, rows)} {name} claims", level)
                if name.endswith("prompt-use"):
                    prompt_use[(used[i].a[1], used[i].a[2])] = rows[i]
            if family:  # what the family passes on, from the share of it decided either way (a null rejected)
                level *= gatekeeping_share(sum(rows[i]["verdict"] in (HOLDS, FAILS) for i in family), len(family),
                                           gamma)
        for i, (row, claim, sides) in enumerate(zip(rows, used, used_sides, strict=True)):
            conditions = [claim.a, claim.b] + ([claim.c] if claim.c else [])
            if row["_paired"] is not None and levels[family_of[i]] == 0:
                row["design"] = "no design: the families before this claim's decided nothing, so its level is 0"
            elif row["_paired"] is not None and "measured_verdict" in row and row["p_holm"] < levels[family_of[i]]:
                # decided by its own test after adjustment: more seeds for it change nothing, its gate decides
                row["design"] = ("no design of its own: its adjusted p is below its family's level, and it waits on "
                                 "its gate (the test column says which)")
            elif row["_paired"] is not None:
                family = families[family_of[i]]  # sized for Holm's first step in its family
                alpha = levels[family_of[i]] / max(1, _tested(family, rows))
                row["seed_differences"] = [float(d) for d in row["_paired"]["differences"]]
                if claim.kind != "comparable":  # a TOST's power is about the margin, not about 0
                    row["mde"] = minimum_detectable_effect(claim, sides, alpha)
                if row["verdict"] == UNCLEAR:
                    policies = len({c[:2] for c in conditions})
                    design = cheapest_design(claim, sides, row["statistic"], policies, alpha)
                    row["design"] = design.describe() if design is not None else \
                        "more than 10 seeds x 100 episodes per task"
                    # adding to the grid's seeds, sized at the level the claim's own p must reach for its family's
                    # adjustment to reject it, the other claims' p as they are
                    gamma = 1.0 if family_of[i] in last else GATEKEEPING_GAMMA
                    step = truncated_holm_threshold([rows[j]["p"] for j in family if j != i], gamma,
                                                    levels[family_of[i]])
                    shared = shared_seeds(*sides)
                    reevaluable = kept_policies is None or all(
                        (suite, c[0], c[1], seed) in kept_policies for c in conditions for seed in shared)
                    extension = cheapest_extension(claim, sides, row["statistic"], policies, step, reevaluable)
                    if extension is not None:
                        row["extension"] = extension.describe()
                    elif reevaluable:
                        row["extension"] = ("not within 10 added seeds x 100 episodes per task, the kept seeds "
                                            "re-evaluated or not")
                    else:
                        row["extension"] = ("not within 10 added seeds x 100 episodes per task (not every kept "
                                            "seed's policy is in this folder to re-evaluate)")
            elif row["verdict"] == UNCLEAR:
                row["design"] = "no design: fewer than 2 seeds shared by every side (run the same seeds for all arms)"
        # the ablations (claim 3 a-c: Robo-MUTUAL visual -> text against each variant) as one family
        ablations = [(r, c.kind, s) for r, c, s in zip(rows, used, used_sides, strict=True)
                     if c.group == "3" and c.kind in ("greater", "comparable") and c.a == ("robomutual", "visual", "text")]
        pool_family([r for r, _, _ in ablations], [k for _, k, _ in ablations], [s for _, _, s in ablations])
        _adjust_pooled([(r, k) for r, k, _ in ablations if "pooled" in r], levels["other"])
        for row, claim in zip(rows, used, strict=True):  # the blind control gates a pooled verdict as it gates the claim
            control = prompt_use.get(claim.gate)
            if "pooled" in row and claim.needs_prompt_use and (control is None or control["verdict"] != HOLDS):
                row["pooled"].update(verdict=UNCLEAR, gated=True)
        for row in rows:
            row.pop("_paired", None)
        out += rows
    return out


def condition_intervals(results: list[dict] | dict) -> dict[tuple[str, str, str, str], tuple]:
    """(suite, method, train, eval) -> (success %, 95% interval over seeds or None), for the figures.
    ``results``: the cells' results, or ``collect`` of them."""
    out = {}
    for key, ep in _collected(results).items():
        values, n = ep.seed_values(), len(ep.seeds)
        mean = float(values.mean())
        if n < 2:
            out[key] = (mean, None)
            continue
        half = max(float(student_t.ppf(0.975, n - 1)) * float(values.std(ddof=1)) / np.sqrt(n),
                   Z95 * float(np.sqrt(ep.seed_variances().mean() / n)))
        out[key] = (mean, (max(0.0, mean - half), min(100.0, mean + half)))  # a success rate lies in [0, 100]
    return out
