"""The three datasets every built-in experiment uses, generated once and kept between runs.

- ``<root>/<suite>_<size>px``: training demos of the suite (policy camera views, canonical instructions);
- ``<root>/<suite>_prompts_<size>px``: held-out demos for visual prompts, generated with seed + 1000 so that
  a prompt never shares an initial state with a training demo;
- ``<root>/corpus_mt50_policycam_<size>px``: the encoder corpus: Meta-World's own 48 MT50 tasks in their native
  form (their own resets, not the suite's constructed families), a random camera per episode (the policy's
  third-person camera half the time, never the wrist), each episode's instruction drawn from its task's
  canonical instruction and TRAINING paraphrases (the held-out evaluation paraphrases never appear). No demo of
  the suite's training or prompt datasets is in it: its episodes are other resets with other seeds.

Generation skips task files that are already complete, so a second run costs nothing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from robomutual.envs.demos import make_jobs, run_jobs, write_summary

PROMPT_SEED_OFFSET = 1000
# The corpus is MT50 drawn with `seed`; when the evaluated suite is mt50 itself, its training demos would be the
# very same episodes (same task keys, same seed), so they are drawn with seed + this offset instead.
CORPUS_SUITE = "mt50"
CORPUS_SUITE_DEMO_OFFSET = 2000


@dataclass(frozen=True)
class BenchmarkData:
    demos: Path
    prompts: Path
    corpus: Path

    @classmethod
    def at(cls, root: str | Path, suite: str, image_size: int) -> BenchmarkData:
        root = Path(root)
        return cls(root / f"{suite}_{image_size}px", root / f"{suite}_prompts_{image_size}px",
                   root / f"corpus_mt50_policycam_{image_size}px")


def generate(jobs, workers: int, summary_path: Path) -> dict[str, object]:
    """Run demo-generation jobs and return the short summary reports keep (the full one goes to summary_path)."""
    start = time.perf_counter()
    summary = write_summary(run_jobs(jobs, workers), summary_path, time.perf_counter() - start)
    return {"folder": str(jobs[0].path.parent), "demos": summary["total_demos"],
            "megabytes": round(summary["total_bytes"] / 1e6, 1), "wall_seconds": round(summary["wall_seconds"], 1),
            "expert_success": {k: v["expert_success"] for k, v in summary["tasks"].items()}}


def generate_corpus(folder: Path, corpus_demos: int, seed: int, image_size: int, workers: int, summary_path: Path,
                    tasks: list[str] | None = None) -> dict[str, object]:
    """Generate (or find complete) the out-of-domain encoder corpus: MT50 tasks in their native form."""
    return generate(make_jobs(CORPUS_SUITE, folder, corpus_demos, seed, image_size, None, 2.0, tasks=tasks,
                              corpus=True), workers, summary_path)


def prepare_suite(data: BenchmarkData, suite: str, num_demos: int, prompt_demos: int, image_size: int, seed: int,
                  workers: int, summary_dir: Path, tasks: list[str] | None = None) -> dict[str, dict]:
    """Generate (or find complete) a suite's training demos and its held-out prompt demos; summaries per dataset."""
    summary_dir.mkdir(parents=True, exist_ok=True)
    demo_seed = seed + CORPUS_SUITE_DEMO_OFFSET if suite == CORPUS_SUITE else seed
    return {
        "demos": generate(make_jobs(suite, data.demos, num_demos, demo_seed, image_size, None, 2.0, tasks=tasks),
                          workers, summary_dir / "generation_demos.json"),
        "prompt_demos": generate(make_jobs(suite, data.prompts, prompt_demos, seed + PROMPT_SEED_OFFSET, image_size,
                                           None, 2.0, tasks=tasks), workers, summary_dir / "generation_prompts.json"),
    }


def prepare(data: BenchmarkData, suite: str, num_demos: int, prompt_demos: int, corpus_demos: int, image_size: int,
            seed: int, workers: int, summary_dir: Path, tasks: list[str] | None = None,
            corpus_tasks: list[str] | None = None) -> dict[str, dict]:
    """``prepare_suite`` and then the corpus: everything the quickstart needs."""
    out = prepare_suite(data, suite, num_demos, prompt_demos, image_size, seed, workers, summary_dir, tasks=tasks)
    out["corpus"] = generate_corpus(data.corpus, corpus_demos, seed, image_size, workers,
                                    summary_dir / "generation_corpus.json", tasks=corpus_tasks)
    return out
