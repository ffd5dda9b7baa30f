"""Where a grid's cells run: ``robomutual experiment grid.toml --launcher=local|ray|slurm``.

    robomutual experiment grid.toml --workers=2                    # local: a pool of 2 processes, 1 thread each
    robomutual experiment grid.toml --launcher=ray                 # a local Ray instance (or --ray_address=...)
    robomutual experiment grid.toml --launcher=slurm               # one SLURM job per training group

The unit of work is a training group: the cells of one trained policy (same suite, method, train modality and
seed; they differ only in their eval modality). A worker trains the group's policy once, then evaluates each of its
cells, so no policy is ever trained twice at the same time. Before any worker starts, the calling process computes
every shared stage the selected cells need (data, corpus, encoders, embedding caches, captions): workers only read
them. Workers rebuild their GridRunner from the grid file recorded in the grid folder, so they keep its markers: a
worker killed mid-cell leaves no result.json, and the re-run redoes that cell, its policy resumed from its last
checkpoint. ``[launcher]`` in the grid file says what one group needs (num_cpus, num_gpus); ``[launcher.slurm]``
is the job template. A group that fails fails the run, with the cell id and the worker's traceback, once the
groups already running have finished (their cells are kept).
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
from robomutual.experiments.grid import Cell, Grid, LauncherSpec, parse_grid, read_grid_file
from robomutual.experiments.runner import ExperimentConfig, GridRunner, _write_json
from robomutual.experiments.timing import utc_stamp
from robomutual.runtime import configure_threads

LAUNCHERS = ("local", "ray", "slurm")
CLUSTER_EXTRA = "pip install 'robomutual[cluster]'"
# Ray re-runs a task whose worker process or node died (never one that raised): the retry resumes the policy
# from its last checkpoint, like a re-run of the grid would.
RAY_RETRIES = 2


class GridTaskError(RobomutualError):
    """A training group failed on a worker (the message holds the cell id and the worker's traceback)."""


@dataclass(frozen=True)
class GroupTask:
    """What a worker needs to run one training group; plain data, pickled to the worker."""

    grid_file: str  # the grid file recorded in the grid folder (the version the folder was checked against)
    source: str  # the grid file as the user named it (cells' reproduce commands name it)
    root: str
    cwd: str  # relative paths in the grid (data_root, datasets) are relative to the caller's folder
    threads: int
    launcher: str
    cells: tuple[Cell, ...]

    @property
    def training_id(self) -> str:
        return self.cells[0].training_id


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
        os.chdir(task.cwd)
        threads = configure_threads(task.threads)
        # the recorded copy (the version this folder was checked against), read as the file the user named
        grid = parse_grid(read_grid_file(task.grid_file), Path(task.source))
        runner = GridRunner(grid, Path(task.root), threads, show_progress=False)
        # which worker ran the group (a retry's replaces it), for finding its logs
        _write_json(runner.training_dir(cell) / "worker.json", outcome.worker)
        for cell in task.cells:
            outcome.results.append(runner.run_cell(cell))
    except Exception:
        outcome.failed, outcome.error = cell.id, traceback.format_exc()
    return outcome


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
    def __init__(self, template: GroupTask) -> None:
        self.template = template  # every field but cells

    def tasks(self, groups: list[list[Cell]]) -> list[GroupTask]:
        return [replace(self.template, cells=tuple(group)) for group in groups]

    def info(self) -> dict:
        """What timing.json records of the session."""
        raise NotImplementedError

    def check_before_work(self, training_ids: list[str]) -> None:
        """Refuse, before any shared stage is computed, what this launcher cannot run (default: nothing)."""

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

    def __init__(self, template: GroupTask, workers: int) -> None:
        super().__init__(template)
        self.workers = workers

    def info(self) -> dict:
        return {"launcher": "local", "workers": self.workers, "threads_per_worker": self.template.threads}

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
    """One ``ray.remote`` task per group with the group's resources; a local Ray instance or ``address``'s."""

    def __init__(self, template: GroupTask, spec: LauncherSpec, address: str | None) -> None:
        super().__init__(template)
        self.spec, self.address, self.submitted = spec, address, 0

    def info(self) -> dict:
        return {
            "launcher": "ray",
            "workers": self.submitted,
            "ray_address": self.address or "local",
            "num_cpus": self.spec.num_cpus,
            "num_gpus": self.spec.num_gpus,
        }

    def run(self, tasks: list[GroupTask]) -> Iterator[GroupOutcome]:
        ray = import_ray()
        started = not ray.is_initialized()  # a caller's (or a test's) connection is used as it is
        if started:
            ray.init(address=self.address)
        try:
            if started and self.address is None:
                have = ray.cluster_resources()
                if self.spec.num_cpus > have.get("CPU", 0) or self.spec.num_gpus > have.get("GPU", 0):
                    raise InputError(
                        f"a training group asks for {self.spec.num_cpus} CPUs and {self.spec.num_gpus} "
                        f"GPUs ([launcher] num_cpus, num_gpus), more than this machine's Ray instance "
                        f"has ({have.get('CPU', 0)} CPUs, {have.get('GPU', 0)} GPUs): it would wait "
                        "forever; lower them or pass --ray_address of a cluster"
                    )
            remote = ray.remote(run_group)
            refs = {
                remote.options(
                    num_cpus=self.spec.num_cpus,
                    num_gpus=self.spec.num_gpus,
                    max_retries=RAY_RETRIES,
                    name=t.training_id,
                ).remote(t): t
                for t in tasks
            }
            self.submitted = len(refs)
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


class SlurmLauncher(Launcher):
    """One SLURM job per group (a job array, through submitit), from ``[launcher.slurm]``'s template."""

    def __init__(self, template: GroupTask, spec: LauncherSpec, folder: Path, job_name: str) -> None:
        super().__init__(template)
        self.spec, self.folder, self.job_name, self.job_ids = spec, folder, job_name, []

    def info(self) -> dict:
        return {"launcher": "slurm", "workers": len(self.job_ids), "jobs": self.job_ids}

    def parameters(self) -> dict:
        """submitit.AutoExecutor's parameters (None: left to SLURM's defaults)."""
        s = self.spec.slurm
        cpus = s.cpus_per_task if s.cpus_per_task is not None else math.ceil(self.spec.num_cpus)
        gpus = s.gpus_per_node if s.gpus_per_node is not None else math.ceil(self.spec.num_gpus)
        return {
            "name": self.job_name,
            "timeout_min": int(s.timeout_min),
            "cpus_per_task": int(cpus),
            "gpus_per_node": int(gpus) or None,
            "mem_gb": s.mem_gb,
            "slurm_partition": s.partition,
            "slurm_setup": list(s.setup) or None,
            "slurm_additional_parameters": dict(s.additional_parameters) or None,
        }

    @property
    def jobs_file(self) -> Path:
        """Which SLURM job each training group was last submitted as (training id -> job id)."""
        return self.folder / "jobs.json"

    def check_before_work(self, training_ids: list[str]) -> None:
        """Refuse the run while a group's job from an earlier submission is still pending or running: a second
        job would train the same policy at the same time, into the same folder. Nothing is submitted then."""
        if not self.jobs_file.is_file():
            return
        submitted = json.loads(self.jobs_file.read_text())
        alive = queued_slurm_jobs()
        clash = sorted({(g, submitted[g]) for g in training_ids if submitted.get(g) in alive})
        if clash:
            listed = ", ".join(f"{group} (job {job}, {alive[job]})" for group, job in clash)
            raise InputError(
                f"{len(clash)} training group(s) are still queued or running from an earlier submission: {listed}. "
                "Nothing was submitted: wait for them (a re-run then submits only what is left) or cancel them with "
                f"scancel {' '.join(job for _, job in clash)}"
            )

    def submit(self, tasks: list[GroupTask]) -> list:
        """Submit one job per task (one sbatch array); the submitit jobs."""
        submitit = import_submitit()
        self.check_before_work([t.training_id for t in tasks])  # again: jobs may have been queued meanwhile
        try:
            executor = submitit.AutoExecutor(folder=self.folder / "%j", cluster="slurm")
        except RuntimeError as exc:  # no srun on PATH
            raise InputError(
                f"--launcher=slurm needs SLURM on this machine (run it on a login node): {exc}"
            ) from exc
        try:
            executor.update_parameters(**self.parameters())
        except (ValueError, NameError, AssertionError) as exc:
            raise InputError(f"[launcher.slurm]: {exc}") from exc
        with executor.batch():
            jobs = [executor.submit(run_group, t) for t in tasks]
        self.job_ids = [job.job_id for job in jobs]
        submitted = json.loads(self.jobs_file.read_text()) if self.jobs_file.is_file() else {}
        submitted.update({t.training_id: job.job_id for t, job in zip(tasks, jobs, strict=True)})
        _write_json(self.jobs_file, submitted)
        return jobs

    def run(self, tasks: list[GroupTask]) -> Iterator[GroupOutcome]:
        submitit = import_submitit()
        jobs = self.submit(tasks)
        by_id = {job.job_id: task for job, task in zip(jobs, tasks, strict=True)}
        print(
            f"[experiment] {len(jobs)} SLURM jobs: {', '.join(self.job_ids)} (logs in {self.folder})",
            flush=True,
        )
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
    # threads per worker: --threads, else what the worker was given, so that workers never oversubscribe cores
    default_threads = {
        "local": 1,
        "ray": max(1, math.floor(spec.num_cpus)),
        "slurm": spec.slurm.cpus_per_task or max(1, math.ceil(spec.num_cpus)),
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
        return LocalLauncher(template, cfg.workers)
    if cfg.launcher == "ray":
        import_ray()  # here, before the shared stages are computed, not after
        return RayLauncher(template, spec, cfg.ray_address)
    import_submitit()
    if shutil.which("sbatch") is None:
        raise InputError("--launcher=slurm needs SLURM's sbatch on PATH: run it on the cluster's login node")
    return SlurmLauncher(template, spec, root / "slurm", f"robomutual-{grid.name}")
