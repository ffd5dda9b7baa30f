"""Config and entry point of ``robomutual demos``."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from robomutual.envs.demos import make_jobs, run_jobs, write_summary
from robomutual.errors import InputError
from robomutual.runs import RunConfig, make_run_dir


@dataclass
class DemosConfig(RunConfig):
    # ambiguous | mt10 | mt50
    suite: str = "ambiguous"
    # Only these tasks of the suite (comma-free list: --tasks='[faucet-open,faucet-close]'); default all.
    tasks: list[str] | None = None
    # Successful demos kept per task.
    num_demos: int = 50
    # Size the cameras render at (px, square).
    image_size: int = 96
    # Episode step budget; default: each task's own (300, or more for slow experts).
    max_steps: int | None = None
    # Parallel worker processes (each renders with one thread); 0 or 1 runs in this process.
    workers: int = 2
    # Give up on a task after num_demos * this many episodes.
    max_attempts_factor: float = 2.0
    # Write the encoder corpus instead: a random camera per episode (the policy's half the time), training texts.
    corpus: bool = False
    # Dataset folder (stable, so re-runs resume); default data/<suite>_<size>px or data/corpus_<suite>_policycam_<size>px
    # (the folder the quickstart, the grids and `robomutual pretrain` use).
    out: Path | None = None


def default_dataset_dir(cfg: DemosConfig) -> Path:
    if cfg.corpus:
        return Path("data") / f"corpus_{cfg.suite}_policycam_{cfg.image_size}px"
    return Path("data") / f"{cfg.suite}_{cfg.image_size}px"


def demos(cfg: DemosConfig) -> Path:
    out = cfg.out or default_dataset_dir(cfg)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"cannot write to the dataset folder {out} ({exc}); pass a writable --out") from exc
    jobs = make_jobs(cfg.suite, out, cfg.num_demos, cfg.seed, cfg.image_size, cfg.max_steps,
                     cfg.max_attempts_factor, tasks=cfg.tasks, corpus=cfg.corpus)
    run_dir = make_run_dir("demos", cfg)
    start = time.perf_counter()
    results = run_jobs(jobs, cfg.workers)
    summary = write_summary(results, run_dir / "generation.json", time.perf_counter() - start)
    (out / "generation.json").write_text((run_dir / "generation.json").read_text())
    for r in results:
        state = "skipped (complete)" if r.skipped else f"expert success {r.successes}/{r.attempts}"
        print(f"  {r.task:<32} {r.demos:>4} demos  {state}")
    rate = summary["steps_per_second_wall"]
    print(f"{summary['total_demos']} demos, {summary['total_bytes'] / 1e6:.1f} MB in {out}"
          + (f"; {rate:.1f} two-view steps/s" if rate else ""))
    return out
