"""The paper's claims, tested on a grid's episodes: holds / does not hold / cannot tell, with an interval.

Each claim compares two conditions (method, train modality, eval modality) of one suite. Its statistic is a
difference of success rates in percentage points: ``a - b`` ("a beats b"), ``a - factor * b`` ("a reaches
``factor`` x b", e.g. cross-modal success >= 0.8 x same-modal), or ``|a - b|`` against a margin ("a and b are
comparable"). Its 95% interval comes from a hierarchical bootstrap that resamples what varies between runs:

1. the seeds, with replacement (the same draw for both sides where they share seeds: a seed fixes a policy's
   initialisation and its evaluation episodes, so the comparison is paired at the seed level);
2. the episodes of each (seed, task), with replacement; the number of successes of n resampled episodes with
   success rate p is Binomial(n, p), which is what is drawn.

A condition's success is the mean over tasks of the per-task rate, then the mean over seeds (as the cells'
``pc_success``). Verdicts: "holds" when the interval lies on the claim's side of zero (inside the margin for
"comparable"), "does not hold" when it lies wholly on the other side, "cannot tell" otherwise. With three
seeds the seed level has few distinct draws, so intervals are wide where seeds disagree, as they should be.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

Condition = tuple[str, str, str]  # (method, train, eval)
HOLDS, FAILS, UNCLEAR = "holds", "does not hold", "cannot tell"
COMPARABLE_MARGIN = 10.0  # percentage points: "comparable performance" in the paper's figure 7 (a) and (c)


@dataclass(frozen=True)
class Claim:
    group: str  # "1" transfer, "2" baselines, "3" ablations
    text: str
    a: Condition
    b: Condition
    kind: str = "greater"  # greater: a > b | ratio: a >= factor * b | comparable: |a - b| <= margin
    factor: float = 1.0


def _cross(method: str, other: str, text: str) -> list[Claim]:
    return [Claim("2", f"{text}, trained on visual goals, prompted with text", (method, "visual", "text"),
                  (other, "visual", "text")),
            Claim("2", f"{text}, trained on text, prompted with visual goals", (method, "text", "visual"),
                  (other, "text", "visual"))]


def paper_claims(methods: set[str]) -> list[Claim]:
    """Every claim of the paper a grid with these methods can test (gaussian_* / alpha_* by their names)."""
    claims = [
        Claim("1", "transfers: trained on visual goals, text prompts reach 0.8 x visual prompts",
              ("robomutual", "visual", "text"), ("robomutual", "visual", "visual"), "ratio", 0.8),
        Claim("1", "transfers: trained on text, visual prompts reach 0.8 x text prompts",
              ("robomutual", "text", "visual"), ("robomutual", "text", "text"), "ratio", 0.8),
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


@dataclass
class Episodes:
    """One condition's outcomes: per seed, per task, the number of episodes and of successes."""

    seeds: list[int]
    tasks: list[str]
    n: np.ndarray  # (seeds, tasks)
    successes: np.ndarray  # (seeds, tasks)

    @property
    def rate(self) -> np.ndarray:
        return self.successes / self.n

    @property
    def pc_success(self) -> float:
        return float(100 * self.rate.mean())

    @property
    def episodes(self) -> int:
        return int(self.n.sum())


def cell_outcomes(result: dict) -> dict[str, tuple[int, int]]:
    """task -> (episodes, successes) of one cell, under the cell's success protocol (any / last step)."""
    info = json.loads(Path(result["eval_info"]).read_text())
    key = result.get("protocol", "success_any")
    out: dict[str, list[int]] = {}
    for episode in info["per_episode"]:
        counts = out.setdefault(episode["task"], [0, 0])
        counts[0] += 1
        counts[1] += bool(episode[key])
    return {task: (n, k) for task, (n, k) in sorted(out.items())}


def collect(results: list[dict]) -> dict[tuple[str, str, str, str], Episodes]:
    """(suite, method, train, eval) -> its episodes over seeds, from the cells' evaluation files."""
    grouped: dict[tuple[str, str, str, str], dict[int, dict[str, tuple[int, int]]]] = {}
    for r in results:
        grouped.setdefault((r["suite"], r["method"], r["train"], r["eval"]), {})[int(r["seed"])] = cell_outcomes(r)
    out = {}
    for key, by_seed in grouped.items():
        seeds = sorted(by_seed)
        tasks = sorted(set().union(*(set(v) for v in by_seed.values())))
        missing = [(s, t) for s in seeds for t in tasks if t not in by_seed[s]]
        if missing:
            raise ValueError(f"{key}: seeds evaluated different tasks (missing {missing[:3]})")
        n = np.array([[by_seed[s][t][0] for t in tasks] for s in seeds], dtype=float)
        k = np.array([[by_seed[s][t][1] for t in tasks] for s in seeds], dtype=float)
        out[key] = Episodes(seeds, tasks, n, k)
    return out


def _draw(ep: Episodes, seed_rows: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Bootstrap replicates (B,) of the condition's success in %, for seed draws ``seed_rows`` (B, S)."""
    n = ep.n[seed_rows]  # (B, S, T)
    k = rng.binomial(n.astype(np.int64), ep.rate[seed_rows])
    return 100 * (k / n).mean(axis=(1, 2))


def bootstrap(a: Episodes, b: Episodes | None = None, reps: int = 10_000, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Replicates of each side's success %; sides that share their seeds draw the same seeds (paired)."""
    rng = np.random.default_rng(seed)
    rows_a = rng.integers(0, len(a.seeds), (reps, len(a.seeds)))
    if b is None:
        return (_draw(a, rows_a, rng),)
    rows_b = rows_a if a.seeds == b.seeds else rng.integers(0, len(b.seeds), (reps, len(b.seeds)))
    return _draw(a, rows_a, rng), _draw(b, rows_b, rng)


def interval(samples: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    lo, hi = np.percentile(samples, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


def check_claim(claim: Claim, a: Episodes, b: Episodes, reps: int = 10_000, seed: int = 0) -> dict:
    ra, rb = bootstrap(a, b, reps, seed)
    if claim.kind == "comparable":
        stat, samples = a.pc_success - b.pc_success, ra - rb
        lo, hi = interval(samples)
        m = COMPARABLE_MARGIN
        verdict = HOLDS if -m <= lo and hi <= m else FAILS if lo > m or hi < -m else UNCLEAR
        measure = f"a - b, comparable within +-{m:g} points"
    else:
        f = claim.factor if claim.kind == "ratio" else 1.0
        stat, samples = a.pc_success - f * b.pc_success, ra - f * rb
        lo, hi = interval(samples)
        verdict = HOLDS if lo > 0 else FAILS if hi < 0 else UNCLEAR
        measure = "a - b" if f == 1.0 else f"a - {f:g} x b"
    ratio = a.pc_success / b.pc_success if b.pc_success > 0 else None
    return {"group": claim.group, "claim": claim.text, "a": "/".join(claim.a), "b": "/".join(claim.b),
            "a_pc": a.pc_success, "b_pc": b.pc_success, "ratio": ratio, "measure": measure, "statistic": stat,
            "ci95": [lo, hi], "verdict": verdict, "seeds": [len(a.seeds), len(b.seeds)],
            "episodes": [a.episodes, b.episodes]}


def check_claims(results: list[dict], reps: int = 10_000) -> list[dict]:
    """Every paper claim whose two sides were measured, per suite."""
    episodes = collect(results)
    out = []
    for suite in sorted({k[0] for k in episodes}):
        methods = {k[1] for k in episodes if k[0] == suite}
        for claim in paper_claims(methods):
            a, b = episodes.get((suite, *claim.a)), episodes.get((suite, *claim.b))
            if a is not None and b is not None:
                out.append({"suite": suite, **check_claim(claim, a, b, reps)})
    return out


def condition_intervals(results: list[dict], reps: int = 10_000) -> dict[tuple[str, str, str, str], tuple]:
    """(suite, method, train, eval) -> (success %, 95% interval) of each condition, for the figures."""
    return {key: (ep.pc_success, interval(bootstrap(ep, reps=reps)[0])) for key, ep in collect(results).items()}
