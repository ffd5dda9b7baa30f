"""The SLURM launcher (``--launcher=slurm``, through submitit): a stage job, then a job array of the training
groups that depends on it (afterok); ``--detach`` submits and returns."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path

from robomutual.errors import InputError
from robomutual.experiments.grid import Cell
from robomutual.experiments.group_task import GridTaskError, GroupOutcome, GroupTask, Jobs, lost_outcome
from robomutual.experiments.launcher_spec import LauncherSpec, SlurmSpec
from robomutual.experiments.launchers import Launcher, import_submitit
from robomutual.experiments.layout import write_json
from robomutual.experiments.slurm_jobs import refuse_while_jobs_run
from robomutual.experiments.timing import utc_stamp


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


class SlurmLauncher(Launcher):
    """One SLURM job computing the shared stages, then one job per group (a job array) that waits on it (afterok),
    through submitit, from ``[launcher.slurm]``'s template (the stage job's: ``[launcher.slurm.stages]`` applied).
    With ``detach`` it submits them and returns; otherwise it waits for them and collects their cells."""

    def __init__(self, template: GroupTask, spec: LauncherSpec, folder: Path, job_name: str, stage_threads: int,
                 jobs: Jobs, detach: bool = False) -> None:
        super().__init__(template, stage_threads, jobs)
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
            self.submitted_stage_job = stages.submit(self.jobs.stages, self.stage_task)
            self.stage_job_id = self.submitted_stage_job.job_id
            write_json(self.stage_job_file, {"job": self.stage_job_id, "cells": len(self.stage_task.cells),
                                              "submitted": utc_stamp()})
            groups.update_parameters(
                slurm_additional_parameters=after_job(self.spec.slurm.additional_parameters, self.stage_job_id))
        else:  # an earlier run's stage job is not this run's: --status must not show it as the current one
            self.stage_job_file.unlink(missing_ok=True)
        try:
            with groups.batch():
                jobs = [groups.submit(self.jobs.group, t) for t in tasks]
        except Exception as exc:
            if self.stage_job_id is None:
                raise
            raise InputError(f"sbatch refused the group jobs ({exc}) after the shared-stage job {self.stage_job_id} "
                             f"was submitted: it runs alone now (and bars a re-run while it does); cancel it with "
                             f"scancel {self.stage_job_id}, fix [launcher.slurm] and re-run") from exc
        self.job_ids = [job.job_id for job in jobs]
        submitted = json.loads(self.jobs_file.read_text()) if self.jobs_file.is_file() else {}
        submitted.update({t.training_id: job.job_id for t, job in zip(tasks, jobs, strict=True)})
        write_json(self.jobs_file, submitted)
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
                outcome = lost_outcome(by_id[job.job_id], f"SLURM job {job.job_id} failed: {exc}")
            yield outcome
