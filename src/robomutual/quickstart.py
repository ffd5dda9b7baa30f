"""``robomutual quickstart``: the most complete pipeline that exists so far, end to end, offline.

Today that is: generate the built-in benchmark (scripted-expert demos of the ``ambiguous`` suite in the
LIBERO layout) and the out-of-domain encoder corpus (MT50 tasks seen from other cameras, paraphrased
instructions), and write a summary. Pretraining, policy training and evaluation join this verb as they land.
``--tiny`` runs the same path at toy size for CI.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from robomutual.envs.demos import make_jobs, run_jobs, write_summary
from robomutual.runs import RunConfig, make_run_dir


@dataclass
class QuickstartConfig(RunConfig):
    name: str = "quickstart"
    # Toy sizes (2 tasks, 2 demos, 32 px) to check the whole path in well under a minute.
    tiny: bool = False
    num_demos: int = 50
    corpus_demos: int = 20
    image_size: int = 96
    workers: int = 2
    # Datasets are kept here between runs, so a second quickstart resumes instead of regenerating.
    data_root: Path = Path("data")


def quickstart(cfg: QuickstartConfig) -> Path:
    if cfg.tiny:
        cfg.num_demos, cfg.corpus_demos, cfg.image_size = 2, 1, 32
    run_dir = make_run_dir("quickstart", cfg)
    tasks = ["drawer-open", "drawer-close"] if cfg.tiny else None
    corpus_tasks = ["drawer-open", "reach"] if cfg.tiny else None
    stages = {
        "demos": (make_jobs("ambiguous", cfg.data_root / f"ambiguous_{cfg.image_size}px", cfg.num_demos, cfg.seed,
                            cfg.image_size, None, 2.0, tasks=tasks), "generation_demos.json"),
        "corpus": (make_jobs("mt50", cfg.data_root / f"corpus_mt50_{cfg.image_size}px", cfg.corpus_demos, cfg.seed,
                             cfg.image_size, None, 2.0, tasks=corpus_tasks, corpus=True), "generation_corpus.json"),
    }
    report: dict[str, object] = {}
    for stage, (jobs, filename) in stages.items():
        print(f"[quickstart] {stage}: {len(jobs)} tasks x {jobs[0].num_demos} demos at {cfg.image_size}px")
        start = time.perf_counter()
        results = run_jobs(jobs, cfg.workers)
        summary = write_summary(results, run_dir / filename, time.perf_counter() - start)
        report[stage] = {"folder": str(jobs[0].path.parent), "demos": summary["total_demos"],
                         "megabytes": summary["total_bytes"] / 1e6, "wall_seconds": summary["wall_seconds"],
                         "expert_success": {k: v["expert_success"] for k, v in summary["tasks"].items()}}
    (run_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"[quickstart] done: {run_dir / 'report.json'}")
    return run_dir
