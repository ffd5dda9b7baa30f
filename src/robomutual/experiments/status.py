"""``robomutual experiment grid.toml --status``: where a grid folder stands, read from its files; nothing runs.

    robomutual experiment grids/builtin.toml --status                            # every cell of the grid
    robomutual experiment grids/builtin.toml --status --only='ambiguous/narrow/*'

A shared stage the selected cells need is done once its marker exists. A cell is finished once its result.json
exists with the episodes the grid asks; else it failed (its group's failed.json, written by the launcher's worker, or
by the launcher for a worker that is gone, names it), or its policy is trained, partly trained (a checkpoint, no
train.done.json) or not started. The SLURM jobs last submitted for the folder (slurm/stage_job.json, slurm/jobs.json)
are listed with their state from squeue, else sacct. Nothing is written, and no grid folder is created.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

from robomutual.errors import InputError
from robomutual.experiments.grid import Cell, Grid
from robomutual.experiments.layout import FAILURE_RECORD, RESULT, GridLayout
from robomutual.experiments.plan import Plan
from robomutual.experiments.slurm_jobs import queued_slurm_jobs, recorded_slurm_jobs

CELL_STATES = ("finished", "re-evaluate", "failed", "trained", "partial", "not started")


def cell_state(layout: GridLayout, cell: Cell) -> tuple[str, str]:
    """The cell's state (one of CELL_STATES) and a note on it, from its files alone."""
    result = layout.cell_dir(cell) / RESULT
    if result.is_file():
        if layout.finished(cell):
            return "finished", ""
        return "re-evaluate", (f"evaluated with {layout.recorded_episodes(cell)} episodes per task, "
                               f"{layout.episodes_per_task(cell)} asked: a re-run evaluates it again")
    training = layout.training_dir(cell)
    failure = training / FAILURE_RECORD
    if failure.is_file():
        record = json.loads(failure.read_text())
        if record.get("cell") == cell.id:
            return "failed", f"{_last_line(record.get('error') or '')} (all of it in {failure})"
    if layout.trained(cell):
        return "trained", "its policy is trained, the cell not evaluated"
    last = training / "train" / "checkpoints" / "last"
    if last.exists():
        step = last.resolve().name
        steps = layout.grid.policy.steps_for(cell.train)
        return "partial", f"its policy's last checkpoint is at step {int(step) if step.isdigit() else step} of {steps}"
    return "not started", ""


def _last_line(error: str, width: int = 100) -> str:
    """A traceback's last line (the exception), cut to ``width`` characters."""
    lines = [line.strip() for line in error.splitlines() if line.strip()]
    last = lines[-1] if lines else "no error recorded"
    return last if len(last) <= width else last[: width - 3] + "..."


def stage_lines(root: Path, plan: Plan) -> list[str]:
    done = [(root / s.marker).is_file() for s in plan.stages]
    lines = [f"shared stages: {sum(done)} of {len(plan.stages)} done"]
    width = max((len(s.name) for s in plan.stages), default=0)
    lines += [f"  {'done' if d else 'not done':9} {s.name.ljust(width)}  {s.marker}"
              for s, d in zip(plan.stages, done, strict=True)]
    return lines


def cell_lines(layout: GridLayout, cells: list[Cell]) -> list[str]:
    states = {c.id: cell_state(layout, c) for c in cells}
    counts = [f"{sum(s == state for s, _ in states.values())} {state}" for state in CELL_STATES]
    lines = [f"cells: {', '.join(counts)}"]
    width = max(len(c.id) for c in cells)
    for cell in sorted(cells, key=lambda c: (c.training_id, c.eval)):
        state, note = states[cell.id]
        lines.append(f"  {state:12} {cell.id.ljust(width)}  {note}".rstrip())
    return lines


def slurm_states(job_ids: list[str]) -> tuple[dict[str, str], str]:
    """Each job's state (squeue for jobs not ended, sacct for the others) and a note on what could not be asked."""
    squeue, sacct = shutil.which("squeue"), shutil.which("sacct")
    if squeue is None and sacct is None:
        return {}, "squeue and sacct are not on PATH here: run --status on the cluster's login node for job states"
    states: dict[str, str] = {}
    notes = []
    if squeue is not None:
        try:
            states.update({j: s for j, s in queued_slurm_jobs().items() if j in job_ids})
        except InputError as exc:
            notes.append(str(exc))
    ended = [j for j in job_ids if j not in states]
    if ended and sacct is None:
        notes.append("sacct is not on PATH: the states of jobs squeue no longer lists are unknown")
    elif ended:
        try:
            states.update(sacct_states(ended))
        except (OSError, subprocess.SubprocessError) as exc:
            notes.append(f"sacct failed: {exc}")
    return states, "; ".join(notes)


def sacct_states(job_ids: list[str]) -> dict[str, str]:
    """The accounting state of each job (COMPLETED, FAILED, TIMEOUT, CANCELLED, OUT_OF_MEMORY, ...)."""
    command = ["sacct", "--noheader", "--parsable2", "--format=JobID,State", f"--jobs={','.join(job_ids)}"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60, check=True)
    states = {}
    for line in done.stdout.splitlines():
        job, _, state = line.strip().partition("|")
        if job in job_ids:  # not its steps (4242.batch, 4242.0)
            states[job] = state.split()[0] if state.strip() else "?"  # "CANCELLED by 1000" -> CANCELLED
    return states


def slurm_lines(root: Path) -> list[str]:
    folder = root / "slurm"
    jobs = recorded_slurm_jobs(folder)
    if not jobs:
        return []
    states, note = slurm_states(list(jobs.values()))
    width = max(len(label) for label in jobs)
    lines = [f"SLURM jobs last submitted ({folder}):"]
    lines += [f"  {label.ljust(width)}  {job:12} {states.get(job, 'unknown')}" for label, job in jobs.items()]
    if note:
        lines.append(f"  ({note})")
    return lines


def status_lines(grid: Grid, root: Path, cells: list[Cell], plan: Plan) -> list[str]:
    """The --status report of ``cells`` (whose plan is ``plan``) in the grid folder ``root``."""
    head = f"[experiment {grid.name}] status of {root} ({len(cells)} of {len(grid.cells)} cells selected)"
    if not root.is_dir():
        head += ": no grid folder yet, nothing has run"
    layout = GridLayout(grid, root)
    return [head, *stage_lines(root, plan), *cell_lines(layout, cells), *slurm_lines(root)]
