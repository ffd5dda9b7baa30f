"""The SLURM jobs a grid folder records (``slurm/stage_job.json``, ``slurm/jobs.json``) and whether they still run:
read by the SLURM launcher, by every launcher before it starts work, and by ``--status``."""

from __future__ import annotations

import getpass
import json
import shutil
import subprocess
from pathlib import Path

from robomutual.errors import InputError

# the stage job's label in refusals and in --status (training ids hold "/": it is never one of theirs)
STAGE_JOB = "shared stages"


def recorded_slurm_jobs(folder: Path) -> dict[str, str]:
    """The SLURM jobs last submitted for a grid folder (its ``slurm/`` folder): label -> job id, the stage job as
    STAGE_JOB (stage_job.json), each training group by its id (jobs.json)."""
    jobs = {}
    if (folder / "stage_job.json").is_file():
        jobs[STAGE_JOB] = json.loads((folder / "stage_job.json").read_text())["job"]
    if (folder / "jobs.json").is_file():
        jobs.update(json.loads((folder / "jobs.json").read_text()))
    return jobs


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
