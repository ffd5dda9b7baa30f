"""A training group as a job (``GroupTask``, plain data pickled to a worker), what came of it (``GroupOutcome``), and
the records its worker leaves in the grid folder; what launchers are given, with the job functions (``Jobs``)."""

from __future__ import annotations

import os
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from robomutual.errors import RobomutualError
from robomutual.experiments.grid import Cell
from robomutual.experiments.layout import CELLS, FAILURE_RECORD, RESULT, WORKER_RECORD, write_json
from robomutual.experiments.timing import utc_stamp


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
    return Path(task.cwd) / task.root / CELLS / training_id / FAILURE_RECORD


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


def record_failure(path: Path, outcome: GroupOutcome) -> None:
    """Write a group's failure where --status finds it; a record that cannot be written is said in the outcome's
    error, never raised (the outcome must still reach the caller)."""
    try:
        write_json(path, {"cell": outcome.failed, "training_id": outcome.training_id, "error": outcome.error,
                           "worker": outcome.worker, "recorded": utc_stamp()})
    except OSError as exc:
        outcome.error = f"{outcome.error}\n(its failure record {path} could not be written: {exc!r})"


def lost_outcome(task: GroupTask, why: str, not_started: bool = False) -> GroupOutcome:
    """The outcome of a group whose worker is gone (killed, out of memory, a job SLURM cancelled), or that
    never started."""
    done = {
        c.id for c in task.cells if (Path(task.cwd) / task.root / CELLS / c.id / RESULT).is_file()
    }
    first = next((c.id for c in task.cells if c.id not in done), task.cells[0].id)
    return GroupOutcome(task.training_id, [c.id for c in task.cells], failed=first, error=why,
                        not_started=not_started)


def started_since(task: GroupTask, since: float) -> bool:
    """Whether a worker began the group after ``since`` (run_group writes worker.json first)."""
    record = Path(task.cwd) / task.root / CELLS / task.training_id / WORKER_RECORD
    return record.is_file() and record.stat().st_mtime >= since


@dataclass(frozen=True)
class Jobs:
    """The functions a launcher runs on its workers (``experiments.jobs``), given to it so that it never imports the
    runner: ``group`` runs a training group, ``stages`` the stage job, ``group_after`` a group after the stage job's
    result (Ray's dependency)."""

    group: Callable[[GroupTask], GroupOutcome]
    stages: Callable[[GroupTask], dict]
    group_after: Callable[[dict | None, GroupTask], GroupOutcome]
