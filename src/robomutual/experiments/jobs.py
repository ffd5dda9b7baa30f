"""What a worker runs: a training group (``run_group``: its policy trained or resumed, then each cell evaluated) and
the stage job (``run_stages``); each rebuilds its GridRunner from the grid file recorded in the grid folder."""

from __future__ import annotations

import os
import socket
import traceback
from pathlib import Path

from robomutual.errors import InputError, RobomutualError
from robomutual.experiments.grid import Cell, parse_grid, read_grid_file
from robomutual.experiments.group_task import GroupOutcome, GroupTask, Jobs, record_failure, worker_info
from robomutual.experiments.layout import WORKER_RECORD, write_json
from robomutual.experiments.runner import GridRunner
from robomutual.runtime import configure_threads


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
        write_json(runner.training_dir(cell) / WORKER_RECORD, outcome.worker)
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


def default_jobs() -> Jobs:
    """The jobs a grid's launcher runs (the functions of this module, picklable by reference)."""
    return Jobs(group=run_group, stages=run_stages, group_after=run_group_after)
