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

import getpass
import json
import math
import multiprocessing
import os
import shutil
import socket
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path

from robomutual.errors import InputError, RobomutualError
from robomutual.experiments.grid import Cell, Grid, LauncherSpec, SlurmSpec, parse_grid, read_grid_file
from robomutual.experiments.plan import Stage
from robomutual.experiments.runner import ExperimentConfig, GridRunner, _write_json
from robomutual.experiments.timing import utc_stamp
from robomutual.runtime import configure_threads

LAUNCHERS = ("local", "ray", "slurm")
CLUSTER_EXTRA = "pip install 'robomutual[cluster]'"
# Ray re-runs a task whose worker process or node died (never one that raised): the retry resumes the policy
# from its last checkpoint, like a re-run of the grid would.
RAY_RETRIES = 2
# where a group's worker records its failure (cells/<training id>/), for --status; removed when a worker starts it
FAILURE_RECORD = "failed.json"


class GridTaskError(RobomutualError):
    """A training group failed on a worker (the message holds the cell id and the worker's traceback)."""


@dataclass(frozen=True)
class GroupTask:
    """What a worker needs to run one training group (run_group), or the stage job (run_stages: its cells are those
    whose shared stages it computes); plain data, pickled to the worker."""

    grid_file: str  # the grid file recorded in the grid folder (the version the folder was checked against)
    source: str  # the grid file as the user named it (cells' reproduce commands name it)
    root: str
    cwd: str  # relative paths in the grid (data_root, datasets) are relative to the caller's folder
    threads: int | None  # None: every core the worker has (configure_threads)
    launcher: str
    cells: tuple[Cell, ...]
    progress: bool = False  # progress bars: only the local launcher's stage job, which runs in the caller's terminal

    @property
    def training_id(self) -> str:
        return self.cells[0].training_id

    @property
    def failure_record(self) -> Path:
        return failure_record(self, self.training_id)


def failure_record(task: GroupTask, training_id: str) -> Path:
    """Where a group's failure is recorded: beside its policy, cells/<training id>/failed.json."""
    return Path(task.cwd) / task.root / "cells" / training_id / FAILURE_RECORD


@dataclass
class GroupOutcome:
    training_id: str
    cells: list[str]
    results: list[dict] = field(default_factory=list)
    failed: str | None = None  # the id of the cell that failed (None: the group finished)
    error: str | None = None  # the worker's traceback, or why the worker is gone
    worker: dict = field(default_factory=dict)
    not_started: bool = False  # never ran: cancelled because another group failed first (not a failure itself)


def worker_info(launcher: str) -> dict:
    info = {
        "launcher": launcher,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "started": utc_stamp(),
    }
    for key in ("SLURM_JOB_ID", "SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID"):
        if key in os.environ:
            info[key.lower()] = os.environ[key]
    return info


def run_group(task: GroupTask) -> GroupOutcome:
    """A worker's job: train the group's policy (or resume it), then evaluate each of its cells.

    It never raises: a failure comes back as the outcome's ``failed`` cell and traceback, whichever launcher
    carried it (exceptions do not all survive Ray's and submitit's pickling alike)."""
    outcome = GroupOutcome(task.training_id, [c.id for c in task.cells], worker=worker_info(task.launcher))
    cell = task.cells[0]
    try:
        task.failure_record.unlink(missing_ok=True)  # an earlier run's failure is not this one's
        os.chdir(task.cwd)
        threads = configure_threads(task.threads)
        # the recorded copy (the version this folder was checked against), read as the file the user named
        grid = parse_grid(read_grid_file(task.grid_file), Path(task.source))
        runner = GridRunner(grid, Path(task.root), threads, show_progress=False)
        # which worker ran the group (a retry's replaces it), for finding its logs
        _write_json(runner.training_dir(cell) / "worker.json", outcome.worker)
        check_stages_seen(runner, list(task.cells))
        for cell in task.cells:
            outcome.results.append(runner.run_cell(cell))
    except Exception:
        outcome.failed, outcome.error = cell.id, traceback.format_exc()
    if outcome.failed is not None:
        record_failure(task.failure_record, outcome)
    return outcome


def check_stages_seen(runner: GridRunner, cells: list[Cell]) -> None:
    """Refuse to run a group whose shared stages are not all marked done here. The stage job computed them before any
    group started, so this node does not see the grid folder it wrote: the group would compute them itself, beside
    every other group doing the same."""
    missing = runner.missing_stages(cells)
    if missing:
        raise InputError(
            f"the shared stages of these cells are not done in {runner.root.resolve()} on {socket.gethostname()}: "
            f"{[s.marker for s in missing]}. They were computed before any group started, so this machine does not "
            "see the grid folder the stage job wrote: the grid folder, data_root and the datasets must be on a "
            "filesystem every node mounts at the same path (docs/experiments.md, 'A shared filesystem')"
        )


def record_failure(path: Path, outcome: GroupOutcome) -> None:
    """Write a group's failure where --status finds it; a record that cannot be written is said in the outcome's
    error, never raised (the outcome must still reach the caller)."""
    try:
        _write_json(path, {"cell": outcome.failed, "training_id": outcome.training_id, "error": outcome.error,
                           "worker": outcome.worker, "recorded": utc_stamp()})
    except OSError as exc:
        outcome.error = f"{outcome.error}\n(its failure record {path} could not be written: {exc!r})"


def run_stages(task: GroupTask) -> dict:
    """The stage job: every shared stage the task's cells need, computed unless its marker says it is done. Unlike
    run_group it raises on failure: a SLURM job must exit non-zero for the group jobs that depend on it (afterok)
    never to start, and Ray fails the tasks that wait on a failed one instead of running them."""
    os.chdir(task.cwd)
    threads = configure_threads(task.threads)
    grid = parse_grid(read_grid_file(task.grid_file), Path(task.source))
    runner = GridRunner(grid, Path(task.root), threads, show_progress=task.progress)
    cells = list(task.cells)
    missing = runner.missing_stages(cells)
    runner.compute_shared_stages(cells)
    left = runner.missing_stages(cells)
    if left:  # the groups would compute these themselves, several at once: never let them start
        raise RobomutualError(f"the stage job ran, yet these shared stages have no marker: {[s.marker for s in left]} "
                              "(plan_grid lists a stage GridRunner does not compute: a bug)")
    return {"computed": [s.marker for s in missing], "worker": worker_info(task.launcher)}


def run_group_after(stages: dict | None, task: GroupTask) -> GroupOutcome:
    """Ray's group task. Ray starts it only once its first argument, the stage task's result, is ready (None: there
    was no stage task), so the group never computes a shared stage itself."""
    return run_group(task)


def _lost(task: GroupTask, why: str, not_started: bool = False) -> GroupOutcome:
    """The outcome of a group whose worker is gone (killed, out of memory, a job SLURM cancelled), or that
    never started."""
    done = {
        c.id for c in task.cells if (Path(task.cwd) / task.root / "cells" / c.id / "result.json").is_file()
    }
    first = next((c.id for c in task.cells if c.id not in done), task.cells[0].id)
    return GroupOutcome(task.training_id, [c.id for c in task.cells], failed=first, error=why,
                        not_started=not_started)


def _started_since(task: GroupTask, since: float) -> bool:
    """Whether a worker began the group after ``since`` (run_group writes worker.json first)."""
    record = Path(task.cwd) / task.root / "cells" / task.training_id / "worker.json"
    return record.is_file() and record.stat().st_mtime >= since


class Launcher:
    def __init__(self, template: GroupTask, stage_threads: int | None) -> None:
        self.template = template  # every field but cells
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

    def __init__(self, template: GroupTask, workers: int, stage_threads: int | None, progress: bool) -> None:
        super().__init__(template, stage_threads)
        self.workers, self.progress = workers, progress

    def info(self) -> dict:
        return {"launcher": "local", "workers": self.workers, "threads_per_worker": self.template.threads}

    def prepare_stages(self, cells: list[Cell], missing: list[Stage]) -> None:
        """The stage job, here and now, with this process's threads: the pool's workers start after it."""
        if missing:
            run_stages(replace(self.stage_job(cells), progress=self.progress))

    def run(self, tasks: list[GroupTask]) -> Iterator[GroupOutcome]:
        dispatched = time.time()
        pool = ProcessPoolExecutor(
            max_workers=min(self.workers, len(tasks)) or 1, mp_context=multiprocessing.get_context("spawn")
        )
        try:
            futures = {pool.submit(run_group, t): t for t in tasks}
            stopping = False
            for future in as_completed(futures):
                task = futures[future]
                if future.cancelled():
                    outcome = _lost(task, "not started: another group failed first", not_started=True)
                else:
                    try:
                        outcome = future.result()
                    except Exception as exc:  # the worker process died (BrokenProcessPool)
                        # Python's pool stops every worker once one dies and fails every pending task: the groups
                        # running beside it stop too (their policies resume from their last checkpoints on the
                        # re-run); the ones that never started are told apart by their worker.json
                        if _started_since(task, dispatched):
                            outcome = _lost(task, f"its worker process died, or the pool stopped as another one "
                                                  f"died: {exc!r}")
                        else:
                            outcome = _lost(task, "not started: the pool stopped as a worker died", not_started=True)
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


class RayLauncher(Launcher):
    """One ``ray.remote`` task per group with the group's resources, after one stage task with the stage job's; a
    local Ray instance or ``address``'s, started with ``[launcher.ray]`` runtime_env."""

    def __init__(self, template: GroupTask, spec: LauncherSpec, address: str | None, stage_threads: int) -> None:
        super().__init__(template, stage_threads)
        self.spec, self.address, self.submitted = spec, address, 0

    def info(self) -> dict:
        stage_cpus, stage_gpus = self.spec.stage_resources()
        return {
            "launcher": "ray",
            "workers": self.submitted,
            "ray_address": self.address or "local",
            "num_cpus": self.spec.num_cpus,
            "num_gpus": self.spec.num_gpus,
            "stage_task": self.stage_task is not None,
            "stage_cpus": stage_cpus,
            "stage_gpus": stage_gpus,
        }

    def connect(self, ray) -> bool:
        """Start (or join) Ray with the grid's runtime_env; whether this launcher started it (and so shuts it down)."""
        env = self.spec.ray.runtime_env
        if ray.is_initialized():  # a caller's (or a test's) connection is used as it is
            if env:
                raise InputError(f"[launcher.ray] runtime_env={env!r} is given, but Ray is already initialized in "
                                 "this process, with its own runtime_env: call ray.shutdown() first, or pass it there")
            return False
        try:
            ray.init(address=self.address, runtime_env=env or None)
        except (ValueError, TypeError) as exc:
            if not env:
                raise
            raise InputError(f"ray.init refused [launcher.ray] runtime_env={env!r}: {exc}") from exc
        return True

    def check_resources(self, ray) -> None:
        """Refuse tasks that this machine's Ray instance could never place: they would wait forever."""
        have = ray.cluster_resources()
        stage_cpus, stage_gpus = self.spec.stage_resources() if self.stage_task is not None else (0, 0)
        for what, cpus, gpus, keys in (("a training group", self.spec.num_cpus, self.spec.num_gpus, "num_cpus, num_gpus"),
                                       ("the stage task", stage_cpus, stage_gpus, "stage_cpus, stage_gpus")):
            if cpus > have.get("CPU", 0) or gpus > have.get("GPU", 0):
                raise InputError(
                    f"{what} asks for {cpus} CPUs and {gpus} GPUs ([launcher] {keys}), more than this machine's Ray "
                    f"instance has ({have.get('CPU', 0)} CPUs, {have.get('GPU', 0)} GPUs): it would wait forever; "
                    "lower them or pass --ray_address of a cluster"
                )

    def submit_stages(self, ray):
        """The stage task's ref, or None without one."""
        if self.stage_task is None:
            return None
        stage_cpus, stage_gpus = self.spec.stage_resources()
        return ray.remote(run_stages).options(
            num_cpus=stage_cpus, num_gpus=stage_gpus, max_retries=RAY_RETRIES, name="shared stages"
        ).remote(self.stage_task)

    def wait_for_stages(self, ray, stages, groups: list) -> None:
        """Raise, naming the stage task's error, if it failed: the group tasks waiting on it would only fail too."""
        try:
            ray.get(stages)
        except Exception as exc:  # a RayTaskError wrapping the stage job's own, or its worker's death
            for ref in groups:
                ray.cancel(ref)
            raise GridTaskError(f"the shared stages failed on Ray, so no training group ran (fix and re-run: "
                                f"finished stages are kept): {exc}") from exc

    def run(self, tasks: list[GroupTask]) -> Iterator[GroupOutcome]:
        ray = import_ray()
        started = self.connect(ray)
        try:
            if started and self.address is None:
                self.check_resources(ray)
            stages = self.submit_stages(ray)
            remote = ray.remote(run_group_after)
            refs = {
                remote.options(
                    num_cpus=self.spec.num_cpus,
                    num_gpus=self.spec.num_gpus,
                    max_retries=RAY_RETRIES,
                    name=t.training_id,
                ).remote(stages, t): t  # Ray starts each only once `stages` is ready
                for t in tasks
            }
            self.submitted = len(refs)
            if stages is not None:
                self.wait_for_stages(ray, stages, list(refs))
            pending = list(refs)
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    try:
                        outcome = ray.get(ref)
                    except Exception as exc:  # the worker or its node died more often than RAY_RETRIES
                        outcome = _lost(refs[ref], f"its Ray task failed: {exc}")
                    yield outcome
        finally:
            if started:
                ray.shutdown()


# the stage job's label in refusals and in --status (training ids hold "/": it is never one of theirs)
STAGE_JOB = "shared stages"


def slurm_parameters(template: SlurmSpec, num_cpus: float, num_gpus: float, name: str) -> dict:
    """submitit.AutoExecutor's parameters of one job of ``template`` (None: left to SLURM's defaults); its CPUs and
    GPUs, unless the template sets them, are ``num_cpus`` and ``num_gpus`` rounded up."""
    cpus = template.cpus_per_task if template.cpus_per_task is not None else math.ceil(num_cpus)
    gpus = template.gpus_per_node if template.gpus_per_node is not None else math.ceil(num_gpus)
    return {
        "name": name,
        "timeout_min": int(template.timeout_min),
        "cpus_per_task": int(cpus),
        "gpus_per_node": int(gpus) or None,
        "mem_gb": template.mem_gb,
        "slurm_partition": template.partition,
        "slurm_setup": list(template.setup) or None,
        "slurm_additional_parameters": dict(template.additional_parameters) or None,
    }


def after_job(additional_parameters: dict, job_id: str) -> dict:
    """The sbatch flags of a job that starts only once job ``job_id`` has succeeded (afterok), and that SLURM
    cancels if it failed (without --kill-on-invalid-dep it would stay pending for ever, DependencyNeverSatisfied).
    A dependency the template gives is kept: joined by a comma, both must hold."""
    theirs = additional_parameters.get("dependency")
    dependency = f"afterok:{job_id}" + (f",{theirs}" if theirs else "")
    return {**additional_parameters, "dependency": dependency, "kill-on-invalid-dep": "yes"}


def recorded_slurm_jobs(folder: Path) -> dict[str, str]:
    """The SLURM jobs last submitted for a grid folder (its ``slurm/`` folder): label -> job id, the stage job as
    STAGE_JOB (stage_job.json), each training group by its id (jobs.json)."""
    jobs = {}
    if (folder / "stage_job.json").is_file():
        jobs[STAGE_JOB] = json.loads((folder / "stage_job.json").read_text())["job"]
    if (folder / "jobs.json").is_file():
        jobs.update(json.loads((folder / "jobs.json").read_text()))
    return jobs


class SlurmLauncher(Launcher):
    """One SLURM job computing the shared stages, then one job per group (a job array) that waits on it (afterok),
    through submitit, from ``[launcher.slurm]``'s template (the stage job's: ``[launcher.slurm.stages]`` applied).
    With ``detach`` it submits them and returns; otherwise it waits for them and collects their cells."""

    def __init__(self, template: GroupTask, spec: LauncherSpec, folder: Path, job_name: str, stage_threads: int,
                 detach: bool = False) -> None:
        super().__init__(template, stage_threads)
        self.spec, self.folder, self.job_name, self.detach = spec, folder, job_name, detach
        self.job_ids: list[str] = []
        self.stage_job_id: str | None = None
        self.submitted_stage_job = None  # the submitit job of the stage job, once submitted

    def info(self) -> dict:
        return {"launcher": "slurm", "workers": len(self.job_ids), "jobs": self.job_ids,
                "stage_job": self.stage_job_id, "detach": self.detach}

    def parameters(self) -> dict:
        """submitit.AutoExecutor's parameters of a group's job."""
        return slurm_parameters(self.spec.slurm, self.spec.num_cpus, self.spec.num_gpus, self.job_name)

    def stage_parameters(self) -> dict:
        """submitit.AutoExecutor's parameters of the stage job."""
        cpus, gpus = self.spec.stage_resources()
        return slurm_parameters(self.spec.stage_slurm(), cpus, gpus, f"{self.job_name}-stages")

    @property
    def jobs_file(self) -> Path:
        """Which SLURM job each training group was last submitted as (training id -> job id)."""
        return self.folder / "jobs.json"

    @property
    def stage_job_file(self) -> Path:
        """The stage job last submitted: its job id, when, and how many cells it computes the stages of."""
        return self.folder / "stage_job.json"

    def check_before_work(self, training_ids: list[str]) -> None:
        """Refuse the run while a group's job, or the stage job, from an earlier submission is still pending or
        running: a second job would train the same policy (or compute the same stage) at the same time, into the
        same folder. Nothing is submitted then."""
        refuse_while_jobs_run(self.folder, training_ids)

    def executor(self, parameters: dict, table: str):
        """A submitit executor for jobs of ``parameters`` (checked by submitit: a bad one is named with ``table``)."""
        submitit = import_submitit()
        try:
            executor = submitit.AutoExecutor(folder=self.folder / "%j", cluster="slurm")
        except RuntimeError as exc:  # no srun on PATH
            raise InputError(
                f"--launcher=slurm needs SLURM on this machine (run it on a login node): {exc}"
            ) from exc
        try:
            executor.update_parameters(**parameters)
        except (ValueError, NameError, AssertionError) as exc:
            raise InputError(f"{table}: {exc}") from exc
        return executor

    def submit(self, tasks: list[GroupTask]) -> list:
        """Submit the stage job, if there is one, then one job per task (one sbatch array) that depends on it; the
        groups' submitit jobs."""
        self.check_before_work([t.training_id for t in tasks])  # again: jobs may have been queued meanwhile
        # both templates are checked before anything is submitted
        groups = self.executor(self.parameters(), "[launcher.slurm]")
        stages = self.executor(self.stage_parameters(), "[launcher.slurm.stages]") if self.stage_task else None
        if stages is not None:
            self.submitted_stage_job = stages.submit(run_stages, self.stage_task)
            self.stage_job_id = self.submitted_stage_job.job_id
            _write_json(self.stage_job_file, {"job": self.stage_job_id, "cells": len(self.stage_task.cells),
                                              "submitted": utc_stamp()})
            groups.update_parameters(
                slurm_additional_parameters=after_job(self.spec.slurm.additional_parameters, self.stage_job_id))
        else:  # an earlier run's stage job is not this run's: --status must not show it as the current one
            self.stage_job_file.unlink(missing_ok=True)
        try:
            with groups.batch():
                jobs = [groups.submit(run_group, t) for t in tasks]
        except Exception as exc:
            if self.stage_job_id is None:
                raise
            raise InputError(f"sbatch refused the group jobs ({exc}) after the shared-stage job {self.stage_job_id} "
                             f"was submitted: it runs alone now (and bars a re-run while it does); cancel it with "
                             f"scancel {self.stage_job_id}, fix [launcher.slurm] and re-run") from exc
        self.job_ids = [job.job_id for job in jobs]
        submitted = json.loads(self.jobs_file.read_text()) if self.jobs_file.is_file() else {}
        submitted.update({t.training_id: job.job_id for t, job in zip(tasks, jobs, strict=True)})
        _write_json(self.jobs_file, submitted)
        print(self.submitted_line(), flush=True)
        return jobs

    def submitted_line(self) -> str:
        first = f"the shared-stage job {self.stage_job_id}, then " if self.stage_job_id else ""
        after = f", which start once {self.stage_job_id} has succeeded" if self.stage_job_id else ""
        return (f"[experiment] SLURM: {first}{len(self.job_ids)} group jobs {', '.join(self.job_ids)}{after} (logs "
                f"in {self.folder})")

    def wait_for_stages(self) -> None:
        """Raise, naming the stage job's error, if it failed: SLURM then cancels the group jobs that wait on it."""
        try:
            self.submitted_stage_job.result()
        except Exception as exc:  # submitit's FailedJobError (the job's traceback) or UncompletedJobError (SLURM's)
            raise GridTaskError(
                f"the shared-stage SLURM job {self.stage_job_id} failed, so no training group ran (SLURM cancels "
                f"their jobs, which depend on it); fix and re-run: finished stages are kept. Its log is in "
                f"{self.folder / self.stage_job_id}:\n{exc}"
            ) from exc

    def dispatch(self, groups: list[list[Cell]], on_result: Callable[[dict], None]) -> None:
        if not self.detach:
            super().dispatch(groups, on_result)
        elif groups:  # submitted, not waited for: --status finds the jobs in the grid folder
            self.submit(self.tasks(groups))

    def run(self, tasks: list[GroupTask]) -> Iterator[GroupOutcome]:
        submitit = import_submitit()
        jobs = self.submit(tasks)
        by_id = {job.job_id: task for job, task in zip(jobs, tasks, strict=True)}
        if self.submitted_stage_job is not None:
            self.wait_for_stages()
        for job in submitit.helpers.as_completed(jobs):
            try:
                outcome = job.result()
            except Exception as exc:  # the job failed outside our code (timeout, memory, cancelled)
                outcome = _lost(by_id[job.job_id], f"SLURM job {job.job_id} failed: {exc}")
            yield outcome


# squeue states of a job that has not ended yet (SLURM's job state codes)
LIVE_SLURM_STATES = {"PENDING", "RUNNING", "CONFIGURING", "COMPLETING", "REQUEUED", "REQUEUE_HOLD", "REQUEUE_FED",
                     "RESIZING", "SUSPENDED", "STOPPED", "SIGNALING", "STAGE_OUT", "SPECIAL_EXIT", "RESV_DEL_HOLD",
                     "POWER_UP_NODE"}


def refuse_while_jobs_run(folder: Path, training_ids: list[str], launcher: str = "slurm") -> None:
    """Refuse a run while a SLURM job recorded in ``folder`` (the grid's slurm/) for one of ``training_ids``, or the
    stage job, is still pending or running, whichever launcher the new run uses (a local re-run of a detached
    grid would otherwise train the same policies beside its queued jobs)."""
    submitted = recorded_slurm_jobs(folder)
    if not submitted:
        return
    if launcher != "slurm" and shutil.which("squeue") is None:
        return  # the grid folder came from a cluster: no job of it can be running on this machine
    alive = queued_slurm_jobs()
    labels = [STAGE_JOB, *training_ids]
    clash = sorted({(g, submitted[g]) for g in labels if submitted.get(g) in alive})
    if clash:
        listed = ", ".join(f"{label} (job {job}, {alive[job]})" for label, job in clash)
        raise InputError(
            f"{len(clash)} SLURM job(s) of an earlier submission of this grid are still queued or running: {listed}. "
            f"Nothing was run (--launcher={launcher}): wait for them (a re-run then does only what is left) or "
            f"cancel them with scancel {' '.join(job for _, job in clash)}"
        )


def queued_slurm_jobs() -> dict[str, str]:
    """This user's SLURM jobs that have not ended, job id -> state, one line per array task (``squeue -r``)."""
    command = ["squeue", "--noheader", "--array", "--format=%i %T", f"--user={getpass.getuser()}"]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=60, check=True)
    except (OSError, subprocess.SubprocessError) as exc:
        raise InputError(
            f"--launcher=slurm could not ask squeue which earlier jobs still run ({' '.join(command)}): {exc}"
        ) from exc
    jobs = {}
    for line in done.stdout.splitlines():
        job, _, state = line.strip().partition(" ")
        if state.strip() in LIVE_SLURM_STATES:
            jobs[job] = state.strip()
    return jobs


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


def make_launcher(cfg: ExperimentConfig, grid: Grid, root: Path) -> Launcher | None:
    """The launcher of ``cfg``; None for the default: every cell in this process, one after another."""
    check_launcher(cfg)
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
        grid_file=str(root / "grid_source" / Path(cfg.grid).name),
        source=str(cfg.grid),
        root=str(root),
        cwd=os.getcwd(),
        threads=cfg.threads or default_threads,
        launcher=cfg.launcher,
        cells=(),
    )
    if cfg.launcher == "local":
        return LocalLauncher(template, cfg.workers, stage_threads, cfg.progress)
    if cfg.launcher == "ray":
        import_ray()  # here, before any work, not after
        return RayLauncher(template, spec, cfg.ray_address, stage_threads)
    import_submitit()
    if shutil.which("sbatch") is None:
        raise InputError("--launcher=slurm needs SLURM's sbatch on PATH: run it on the cluster's login node")
    return SlurmLauncher(template, spec, root / "slurm", f"robomutual-{grid.name}", stage_threads, cfg.detach)
