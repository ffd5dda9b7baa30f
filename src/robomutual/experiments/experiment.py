"""``robomutual experiment <grid file>``: the verb on top of the grid's layers.

    robomutual experiment grids/builtin.toml                       # the whole grid; re-run to resume
    robomutual experiment grids/builtin.toml --only='ambiguous/robomutual/*'   # a subset (shell-style patterns)
    robomutual experiment grids/builtin.toml --launcher=slurm      # where the cells run (experiments.launchers)
    robomutual report outputs/experiment/builtin                   # the report again, from finished cells

The layers, read top-down: the grid file (``grid``: what cells exist) -> the plan (``plan``: what must be computed)
-> the grid folder's layout (``layout``: where each cell's files live) -> the stages and cells (``runner``: what
computing means) -> the workers' jobs (``jobs``) -> the launchers (``launchers``, ``ray_launcher``,
``slurm_launcher``: where it runs; they are given jobs and never import the runner). Archive, report and status
read the layout.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import replace
from pathlib import Path

from robomutual.errors import InputError
from robomutual.experiments.archive_import import import_archive
from robomutual.experiments.config import ExperimentConfig
from robomutual.experiments.grid import Grid, load_grid
from robomutual.experiments.group_task import GroupTask, Jobs
from robomutual.experiments.jobs import default_jobs
from robomutual.experiments.launchers import LAUNCHERS, Launcher, LocalLauncher, import_ray, import_submitit
from robomutual.experiments.layout import (
    GRID_INFO,
    GRID_SOURCE,
    TIMING,
    check_same_grid,
    finished_cells,
    grid_folder,
    write_json,
)
from robomutual.experiments.plan import plan_grid, select_cells
from robomutual.experiments.ray_launcher import RayLauncher
from robomutual.experiments.report import write_report
from robomutual.experiments.runner import GridRunner
from robomutual.experiments.slurm_jobs import refuse_while_jobs_run
from robomutual.experiments.slurm_launcher import SlurmLauncher
from robomutual.experiments.status import status_lines
from robomutual.experiments.timing import SessionTiming
from robomutual.runtime import configure_threads


def run_experiment(cfg: ExperimentConfig) -> Path:
    if not cfg.grid:
        raise InputError("a grid file is required: `robomutual experiment grids/builtin.toml`")
    if cfg.import_stages and not cfg.import_results:
        raise InputError("--import_stages names an archive's shared stages: it needs --import_results=<archive>")
    if cfg.import_only and not cfg.import_results:
        raise InputError("--import_only copies an archive in and runs no cell: it needs --import_results=<archive> "
                         "(written by `robomutual archive`)")
    if cfg.status and (cfg.plan or cfg.import_results or cfg.detach):
        raise InputError("--status reads the grid folder and runs nothing: drop --plan, --import_results and --detach")
    if cfg.detach and cfg.import_only:
        raise InputError("--import_only runs no cell, so it submits no job to --detach from: drop one of them")
    grid = load_grid(cfg.grid)
    cells = select_cells(grid.cells, cfg.only)
    plan = plan_grid(grid, cells)  # every cell's configs validated before any work
    if cfg.plan:
        print("\n".join([f"[experiment {grid.name}] plan of {cfg.grid}:", *plan.lines()]), flush=True)
        return Path(cfg.grid)
    root = grid_folder(cfg, grid)
    if cfg.status:
        check_same_grid(root, cfg.grid)
        print("\n".join(status_lines(grid, root, cells, plan)), flush=True)
        return root
    check_launcher(cfg)
    threads = configure_threads(cfg.threads)
    root.mkdir(parents=True, exist_ok=True)
    check_same_grid(root, cfg.grid)
    recorded = root / GRID_SOURCE / Path(cfg.grid).name
    recorded.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(cfg.grid, recorded)
    write_json(root / GRID_INFO, {"name": grid.name, "source": str(cfg.grid), "cells": len(grid.cells),
                                     "methods": {k: m.to_dict() for k, m in grid.methods.items()}})
    launcher = make_launcher(cfg, grid, root)
    if launcher is not None:  # e.g. SLURM jobs of an earlier submission still queued: refused before any work
        launcher.check_before_work(sorted({c.training_id for c in cells}))
    else:  # the jobs of an earlier detached SLURM submission bar a local run too
        refuse_while_jobs_run(root / "slurm", sorted({c.training_id for c in cells}), launcher="local")
    runner = GridRunner(grid, root, threads, cfg.progress)
    launcher_info = launcher.info if launcher else (lambda: {"launcher": "local", "workers": 1})
    # the session's time counts from here, the import's regenerated shared stages included
    with SessionTiming(root / TIMING, len(cells), launcher_info) as timing:
        if cfg.import_results:
            import_archive(runner, cfg.import_results, cells, cfg.grid, merge_timing=timing.merge,
                           stages=cfg.import_stages)
        if cfg.import_only:
            left = [c for c in cells if not runner.finished(c)]
            groups = sorted({c.training_id for c in left})
            print(f"[experiment {grid.name}] --import_only: {len(cells) - len(left)} of {len(cells)} cells finished, "
                  f"{len(left)} left to run in {len(groups)} training groups (run them with --only, without "
                  f"--import_only): {', '.join(groups) or 'none'}", flush=True)
        else:
            runner.run(cells, launcher, on_result=timing.cell_finished)
    if cfg.detach and launcher.info()["workers"]:  # with nothing left to submit, the report is written as usual
        print(f"[experiment {grid.name}] submitted; the jobs run on without this process: `robomutual experiment "
              f"{cfg.grid} --status --output_dir={root}` shows where they stand, `robomutual report {root}` writes "
              "the report once they are done", flush=True)
        return root
    if cfg.import_only and not finished_cells(root):
        print(f"[experiment {grid.name}] no finished cell here yet, so no report", flush=True)
        return root
    report = write_report(root)
    print(f"[experiment {grid.name}] report -> {report}")
    return root


def check_launcher(cfg: ExperimentConfig) -> None:
    """Refuse a launcher name or a flag that does not apply, before any work."""
    if cfg.launcher not in LAUNCHERS:
        raise InputError(f"--launcher={cfg.launcher!r} is not one of {', '.join(LAUNCHERS)}")
    if cfg.workers < 1:
        raise InputError(f"--workers={cfg.workers} must be >= 1")
    if cfg.workers != 1 and cfg.launcher != "local":
        raise InputError(
            f"--workers applies to --launcher=local; with --launcher={cfg.launcher} as many groups run "
            "at once as the resources allow ([launcher] num_cpus, num_gpus)"
        )
    if cfg.ray_address is not None and cfg.launcher != "ray":
        raise InputError(f"--ray_address applies to --launcher=ray, not --launcher={cfg.launcher}")
    if cfg.detach and cfg.launcher != "slurm":
        raise InputError(f"--detach applies to --launcher=slurm, whose jobs outlive this process; with "
                         f"--launcher={cfg.launcher} the workers end with it")


def make_launcher(cfg: ExperimentConfig, grid: Grid, root: Path, jobs: Jobs | None = None) -> Launcher | None:
    """The launcher of ``cfg``; None for the default: every cell in this process, one after another. ``jobs``: what
    its workers run (default: ``experiments.jobs``' functions)."""
    check_launcher(cfg)
    jobs = jobs or default_jobs()
    if cfg.launcher == "local" and cfg.workers == 1:
        return None
    spec = replace(
        grid.launcher,
        num_cpus=cfg.num_cpus if cfg.num_cpus is not None else grid.launcher.num_cpus,
        num_gpus=cfg.num_gpus if cfg.num_gpus is not None else grid.launcher.num_gpus,
    )
    if spec.num_cpus <= 0 or spec.num_gpus < 0:
        raise InputError(f"--num_cpus={spec.num_cpus} must be > 0 and --num_gpus={spec.num_gpus} >= 0")
    stage_cpus = spec.stage_resources()[0]
    stage_slurm = spec.stage_slurm()
    # threads per worker: --threads, else what the worker was given, so that workers never oversubscribe cores
    default_threads = {
        "local": 1,
        "ray": max(1, math.floor(spec.num_cpus)),
        "slurm": spec.slurm.cpus_per_task or max(1, math.ceil(spec.num_cpus)),
    }[cfg.launcher]
    # the stage job's: local, this process's (every core, as a run without workers); elsewhere the job's CPUs
    stage_threads = cfg.threads or {
        "local": None,
        "ray": max(1, math.floor(stage_cpus)),
        "slurm": stage_slurm.cpus_per_task or max(1, math.ceil(stage_cpus)),
    }[cfg.launcher]
    template = GroupTask(
        grid_file=str(root / GRID_SOURCE / Path(cfg.grid).name),
        source=str(cfg.grid),
        root=str(root),
        cwd=os.getcwd(),
        threads=cfg.threads or default_threads,
        launcher=cfg.launcher,
        cells=(),
    )
    if cfg.launcher == "local":
        return LocalLauncher(template, cfg.workers, stage_threads, cfg.progress, jobs)
    if cfg.launcher == "ray":
        import_ray()  # here, before any work, not after
        return RayLauncher(template, spec, cfg.ray_address, stage_threads, jobs)
    import_submitit()
    if shutil.which("sbatch") is None:
        raise InputError("--launcher=slurm needs SLURM's sbatch on PATH: run it on the cluster's login node")
    return SlurmLauncher(template, spec, root / "slurm", f"robomutual-{grid.name}", stage_threads, jobs,
                          cfg.detach)
