"""Where a grid's cells run: ``robomutual experiment grid.toml --launcher=local|ray|slurm``.

    robomutual experiment grid.toml --workers=2                    # local: a pool of 2 processes, 1 thread each
    robomutual experiment grid.toml --launcher=ray                 # a local Ray instance (or --ray_address=...)
    robomutual experiment grid.toml --launcher=slurm               # a stage job, then one job per training group
    robomutual experiment grid.toml --launcher=slurm --detach      # the same, submitted; this process returns at once

The unit of work is a training group: the cells of one trained policy (same suite, method, train modality and
seed; they differ only in their eval modality). A worker trains the group's policy once, then evaluates each of its
cells, so no policy is ever trained twice at the same time. Before any group starts, one stage job computes every
shared stage the selected cells need that is not done yet (data, corpus, encoders, gap statistics, embedding
caches, captions): the local launcher runs it in this process; Ray runs it as one task that the group tasks wait on,
and SLURM as one job that the group jobs depend on (afterok), each with ``[launcher]`` stage_cpus and stage_gpus, so
that nothing heavy runs on the submitting machine (a login node). Workers only read the stages. Workers rebuild their
GridRunner from the grid file recorded in the grid folder, so they keep its markers: a worker killed mid-cell leaves
no result.json, and the re-run redoes that cell, its policy resumed from its last checkpoint. ``[launcher]`` in the
grid file says what one group needs (num_cpus, num_gpus); ``[launcher.slurm]`` is the job template,
``[launcher.slurm.stages]`` the stage job's changes to it, ``[launcher.ray]`` runtime_env Ray's. A group that fails
fails the run, with the cell id and the worker's traceback, once the groups already running have finished (their
cells are kept); its worker records it in the group's ``failed.json`` for ``--status``.
"""

from __future__ import annotations

import multiprocessing
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from pathlib import Path

from robomutual.errors import InputError
from robomutual.experiments.grid import Cell
from robomutual.experiments.group_task import (
    GridTaskError,
    GroupOutcome,
    GroupTask,
    Jobs,
    failure_record,
    lost_outcome,
    record_failure,
    started_since,
)
from robomutual.experiments.plan import Stage
from robomutual.experiments.slurm_jobs import refuse_while_jobs_run

LAUNCHERS = ("local", "ray", "slurm")
CLUSTER_EXTRA = "pip install 'robomutual[cluster]'"


class Launcher:
    def __init__(self, template: GroupTask, stage_threads: int | None, jobs: Jobs) -> None:
        self.template = template  # every field but cells
        self.jobs = jobs  # what the workers run (experiments.jobs.default_jobs)
        self.stage_threads = stage_threads
        self.stage_task: GroupTask | None = None  # the stage job still to run before the groups (None: none)

    def tasks(self, groups: list[list[Cell]]) -> list[GroupTask]:
        return [replace(self.template, cells=tuple(group)) for group in groups]

    def info(self) -> dict:
        """What timing.json records of the session."""
        raise NotImplementedError

    def check_before_work(self, training_ids: list[str]) -> None:
        """Refuse, before any shared stage is computed, what this launcher cannot run: by default a run while SLURM
        jobs of an earlier detached submission of the grid still queue or run."""
        refuse_while_jobs_run(Path(self.template.root) / "slurm", training_ids, launcher=self.template.launcher)

    def prepare_stages(self, cells: list[Cell], missing: list[Stage]) -> None:
        """Have the shared stages ``cells`` need computed before any of their groups runs: by default as a stage
        job submitted ahead of the groups, which wait on it (none when ``missing`` is empty: every marker is there)."""
        self.stage_task = self.stage_job(cells) if missing else None
        if missing:
            print(f"[experiment] {len(missing)} shared stage(s) to compute first, as one {self.template.launcher} "
                  f"job: {', '.join(s.name for s in missing)}", flush=True)

    def stage_job(self, cells: list[Cell]) -> GroupTask:
        return replace(self.template, cells=tuple(cells), threads=self.stage_threads)

    def run(self, tasks: list[GroupTask]) -> Iterator[GroupOutcome]:
        """Each task's outcome, as tasks finish."""
        raise NotImplementedError

    def dispatch(self, groups: list[list[Cell]], on_result: Callable[[dict], None]) -> None:
        """Run every group; ``on_result`` for each finished cell; raise naming each failed cell once all are done."""
        if not groups:
            return
        failures, not_started = [], []
        for outcome in self.run(self.tasks(groups)):
            for result in outcome.results:
                on_result(result)
            if outcome.not_started:
                not_started.append(outcome.training_id)
            elif outcome.error is not None:
                failures.append(outcome)
                if not outcome.worker:  # a worker that is gone wrote no failure record
                    record_failure(failure_record(self.template, outcome.training_id), outcome)
                print(
                    f"[experiment] {outcome.failed} FAILED on {_where(outcome)}; the groups already running "
                    f"go on:\n{outcome.error}",
                    file=sys.stderr,
                    flush=True,
                )
        if failures:
            lines = [
                f"{len(failures)} of {len(groups)} training groups failed (finished cells are kept; fix and "
                "re-run to resume):"
            ]
            lines += [f"cell {o.failed} (group {o.training_id}) on {_where(o)}:\n{o.error}" for o in failures]
            if not_started:
                lines.append(f"{len(not_started)} training group(s) did not start, as a group had failed (a re-run "
                             f"runs them): {', '.join(sorted(not_started))}")
            raise GridTaskError("\n".join(lines))


def _where(outcome: GroupOutcome) -> str:
    w = outcome.worker
    if not w:
        return "a worker that is gone"
    job = f", SLURM job {w['slurm_job_id']}" if "slurm_job_id" in w else ""
    return f"{w['launcher']} worker {w['host']} pid {w['pid']}{job}"


class LocalLauncher(Launcher):
    """A pool of ``workers`` processes ("spawn": no state inherited from this process), one group each at a time."""

    def __init__(self, template: GroupTask, workers: int, stage_threads: int | None, progress: bool,
                 jobs: Jobs) -> None:
        super().__init__(template, stage_threads, jobs)
        self.workers, self.progress = workers, progress

    def info(self) -> dict:
        return {"launcher": "local", "workers": self.workers, "threads_per_worker": self.template.threads}

    def prepare_stages(self, cells: list[Cell], missing: list[Stage]) -> None:
        """The stage job, here and now, with this process's threads: the pool's workers start after it."""
        if missing:
            self.jobs.stages(replace(self.stage_job(cells), progress=self.progress))

    def run(self, tasks: list[GroupTask]) -> Iterator[GroupOutcome]:
        dispatched = time.time()
        pool = ProcessPoolExecutor(
            max_workers=min(self.workers, len(tasks)) or 1, mp_context=multiprocessing.get_context("spawn")
        )
        try:
            futures = {pool.submit(self.jobs.group, t): t for t in tasks}
            stopping = False
            for future in as_completed(futures):
                task = futures[future]
                if future.cancelled():
                    outcome = lost_outcome(task, "not started: another group failed first", not_started=True)
                else:
                    try:
                        outcome = future.result()
                    except Exception as exc:  # the worker process died (BrokenProcessPool)
                        # Python's pool stops every worker once one dies and fails every pending task: the groups
                        # running beside it stop too (their policies resume from their last checkpoints on the
                        # re-run); the ones that never started are told apart by their worker.json
                        if started_since(task, dispatched):
                            outcome = lost_outcome(task, f"its worker process died, or the pool stopped as another one "
                                                  f"died: {exc!r}")
                        else:
                            outcome = lost_outcome(task, "not started: the pool stopped as a worker died", not_started=True)
                if outcome.error is not None and not stopping:  # the groups not started yet never start
                    stopping = True
                    for other in futures:
                        other.cancel()
                yield outcome
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


def import_ray():
    try:
        import ray
    except ImportError as exc:
        raise InputError(f"--launcher=ray needs Ray, which is not installed: {CLUSTER_EXTRA}") from exc
    return ray


def import_submitit():
    try:
        import submitit
    except ImportError as exc:
        raise InputError(f"--launcher=slurm needs submitit, which is not installed: {CLUSTER_EXTRA}") from exc
    return submitit
