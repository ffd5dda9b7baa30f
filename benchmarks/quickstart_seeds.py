"""The quickstart over several seeds: each condition's success as the mean with the seeds' range (issue 41).

    for s in 0 1 2; do robomutual quickstart --seed=$s --output_dir=outputs/qs_seed$s --data_root=data_seed$s; done
    python benchmarks/quickstart_seeds.py outputs/qs_seed0 outputs/qs_seed1 outputs/qs_seed2
    python benchmarks/quickstart_seeds.py results/quickstart_seeds/seed*.json    # the kept reports


Each run is a whole replicate (its own demos, prompt demos, corpus, encoder, policy and evaluation episodes: the
quickstart's ``--seed`` seeds them all; give each seed its own ``--data_root``, since demo files record their seed
and a folder of another seed's files is refused). Reads each run's ``report.json`` and prints a Markdown table:
success per condition (100 episodes each per seed), the prompt's gain over the blind control, the kept fractions
of the visual prompts' gain (as it is and projected), the wrong control as a ratio of visual success, and each
stage's wall time. The range is the seeds' min and max, not an interval.

A run folder vanishes with its machine; its report.json (a few kB) is what the table needs: ``--keep=<folder>``
copies each run's into ``<folder>/seed<seed>.json`` (results/quickstart_seeds/ is kept in git), so seeds run in
different sessions make one table, and the script reads those files as it reads run folders.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from robomutual.quickstart import CONDITIONS as QUICKSTART_CONDITIONS

CONDITIONS = ("visual", "text", "text, projected", "paraphrase", "paraphrase, projected", "wrong (visual)", "blind")
KEPT = ("kept_text", "kept_text, projected", "kept_paraphrase", "kept_paraphrase, projected")


def _label(condition: str) -> str:
    """The condition as the table names it: a projected one with its projection mode, so no projected number is
    quoted without it (the quickstart's conditions say which mode each uses)."""
    mode = QUICKSTART_CONDITIONS[condition][3]
    return condition if mode == "none" else f"{condition} (`{mode}`)"


def _cell(values: list[float], digits: int = 1) -> str:
    mean = sum(values) / len(values)
    each = " / ".join(f"{v:.{digits}f}" for v in values)
    return f"{mean:.{digits}f} [{min(values):.{digits}f}, {max(values):.{digits}f}] ({each})"


def seeds_table(reports: list[dict]) -> str:
    rows = ["| what | mean [seeds' min, max] (each seed) |", "|---|---|"]
    for condition in CONDITIONS:
        values = [r["eval"][condition]["mean_pc_success"] for r in reports if condition in r["eval"]]
        if len(values) == len(reports):
            rows.append(f"| {_label(condition)} (%) | {_cell(values)} |")
    wrong = [r["eval"]["wrong (visual)"]["mean_pc_success"] / r["eval"]["visual"]["mean_pc_success"]
             for r in reports if r["eval"]["visual"]["mean_pc_success"] > 0]
    if len(wrong) == len(reports):
        rows.append(f"| wrong / visual | {_cell(wrong, 2)} |")
    rows.append(f"| visual - blind (points) | {_cell([r['prompt_gain']['visual_minus_blind'][0] for r in reports])} |")
    for key in KEPT:
        values = [r["prompt_gain"][key][0] for r in reports if r["prompt_gain"].get(key)]
        if len(values) == len(reports):
            rows.append(f"| kept {_label(key.removeprefix('kept_'))} (of visual - blind) | {_cell(values, 2)} |")
    for stage in ("data", "pretrain", "train", "eval", "total"):
        rows.append(f"| {stage} (min) | {_cell([r['seconds'][stage] / 60 for r in reports])} |")
    return "\n".join(rows)


def per_task_table(reports: list[dict], conditions: tuple[str, ...] = ("visual", "text", "blind")) -> str:
    """Success per task and condition, the mean over the seeds (10 episodes per task and seed)."""
    tasks = sorted(reports[0]["eval"]["visual"]["per_task"])
    rows = ["| condition | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for condition in conditions:
        means = [sum(r["eval"][condition]["per_task"][t] for r in reports) / len(reports) for t in tasks]
        rows.append(f"| {condition} | " + " | ".join(f"{m:.0f}" for m in means) + " |")
    return "\n".join(rows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path,
                   help="quickstart run folders (each with report.json), or kept report files (seed<s>.json)")
    p.add_argument("--keep", type=Path, default=None,
                   help="copy each run's report.json to <keep>/seed<seed>.json (e.g. results/quickstart_seeds)")
    args = p.parse_args()
    reports = []
    for run in args.runs:
        path = run if run.suffix == ".json" else run / "report.json"
        if not path.is_file():
            raise SystemExit(f"{path} does not exist: pass the folders of finished quickstart runs or their kept "
                             "report files")
        reports.append(json.loads(path.read_text()))
    seeds = [r.get("seed") for r in reports]  # recorded since 2026-12-24
    if len({s for s in seeds if s is not None}) < sum(s is not None for s in seeds):
        raise SystemExit(f"two of the runs have one seed ({seeds}): a table over seeds needs each once")
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        for report, seed in zip(reports, seeds, strict=True):
            if seed is None:
                raise SystemExit("a report records no seed (a quickstart from before 2026-12-24): it cannot be kept by its seed")
            (args.keep / f"seed{seed}.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"{len(reports)} quickstart runs: {', '.join(str(r) for r in args.runs)}\n")
    print(seeds_table(reports))
    print(f"\nPer task, the mean over the {len(reports)} runs:\n")
    print(per_task_table(reports))


if __name__ == "__main__":
    main()
