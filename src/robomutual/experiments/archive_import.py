"""``robomutual experiment --import_results=<archive>``: an archive's finished cells copied into a grid folder, once
this machine is shown to compute the same inputs (above the runner, whose stages regenerate them)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from robomutual.errors import InputError
from robomutual.experiments.archive import (
    _check_complete,
    _copy_cell,
    _inputs,
    carried_stages,
    environment,
    install_carried_stages,
)
from robomutual.experiments.grid import Cell
from robomutual.experiments.layout import (
    CELLS,
    GRID_SOURCE,
    RESULT,
    SHARED,
    TIMING,
    finished_cells,
    read_result,
    same_grid,
)
from robomutual.experiments.runner import GridRunner
from robomutual.experiments.timing import merge_timing as merge_timing_files


def _digest_differences(cell_id: str, recorded: dict, here: dict[str, str]) -> list[str]:
    """The inputs whose digest here is not the one the archived cell recorded, one line each."""
    return [f"{cell_id}: {name} {recorded.get(name, 'missing')[:12]} archived, {digest[:12]} here"
            for name, digest in here.items() if recorded.get(name) != digest]


def import_archive(runner: GridRunner, archive: str | Path, cells: list[Cell], grid_file: str | Path,
                   merge_timing: Callable[[Path], None] | None = None, stages: str | Path | None = None) -> int:
    """Copy into ``runner``'s grid folder the archived cells among ``cells`` that it has not finished, after
    checking that the archive holds this grid and that the data regenerated here has the archived digests, then
    installing the archive's carried stages where the folder lacks them, checking that every imported cell's shared
    inputs have the digests this machine has, and that its policy is the one its siblings here (finished cells, a
    trained policy) have. Returns how many cells were imported; imports nothing where anything differs (and
    installs no stage where the data differs). ``merge_timing`` merges the archive's timing.json into the
    folder's (default: directly)."""
    archive, grid_file = Path(archive), Path(grid_file)
    recorded_grid = archive / GRID_SOURCE / grid_file.name
    if not recorded_grid.is_file():
        raise InputError(f"{archive} is not an archive of {grid_file.name} (no grid_source/{grid_file.name} in it)")
    if not same_grid(recorded_grid, grid_file):
        raise InputError(f"{archive} holds results of another version of the grid (kept in {recorded_grid}) than "
                         f"{grid_file}; run without --import_results, or with the archive of this grid")
    archived = {c.relative_to(archive / CELLS).as_posix(): c for c in finished_cells(archive)}
    chosen = [c for c in cells if c.id in archived and not runner.finished(c)]
    stages_dir = Path(stages) if stages is not None else archive / SHARED
    carried = carried_stages(stages_dir)
    if stages is not None and not carried:
        raise InputError(f"--import_stages={stages} holds no finished shared stage (no *done.json with its files): "
                         "pass the `shared/` folder `robomutual archive` wrote beside the cells")
    if chosen and not carried:
        # git keeps an archive's text only (results/*/shared/ is ignored): from a clone the stages are computed here
        print(f"[experiment] note: {archive} carries no shared stages (encoders, statistics, embeddings: git keeps "
              "only an archive's text), so those this grid folder lacks are computed here, and its cells are imported "
              "only where their digests match this machine's; on another CPU model the encoder will differ and the import will be "
              "refused. To resume elsewhere, bring the `shared/` folder `robomutual archive` wrote and pass "
              "--import_stages=<it>", flush=True)
    mismatches, notices, recorded_inputs = [], set(), {}
    for cell in chosen:
        _check_complete(archived[cell.id])
        recorded_inputs[cell.id] = _inputs(archived[cell.id])
        if recorded_inputs[cell.id] is None:
            raise InputError(f"{archived[cell.id] / RESULT} records no input digests (an archive from before "
                             "they existed): its cells cannot be checked against this machine's, so none is imported")
        # the data first (regenerated here where missing): where it differs, no stage of the archive is installed
        data = runner.data(cell.suite)
        here = {"demos": runner.digest(data.demos), "prompt_demos": runner.digest(data.prompts)}
        mismatches += _digest_differences(cell.id, recorded_inputs[cell.id], here)
    installed: list[str] = []
    if not mismatches:
        installed = install_carried_stages(stages_dir, runner.shared) if chosen else []
        if installed:
            print(f"[experiment] installed the archive's shared stages: {', '.join(installed)}", flush=True)
    here_environment = environment(runner.threads or 0)
    for cell in chosen if not mismatches else []:
        recorded = recorded_inputs[cell.id]
        runner.trained_policy(cell, shared_only=True)  # the shared stages, regenerated here where missing
        mismatches += _digest_differences(cell.id, recorded, runner.shared_input_digests(cell))
        policy = recorded.get("policy")
        siblings = runner.sibling_results(cell)
        siblings += [archived[c.id] / RESULT for c in chosen if c.training_id == cell.training_id]
        for sibling in siblings:
            other = (read_result(sibling.parent).get("inputs") or {}).get("policy")
            if other is not None and other != policy:
                mismatches.append(f"{cell.id}: policy {policy[:12]} archived, {other[:12]} in {sibling.parent}")
        if runner.trained(cell):
            trained = runner.digest(runner.training_dir(cell) / "train" / "checkpoints" / "last")
            if trained != policy:
                mismatches.append(f"{cell.id}: policy {policy[:12]} archived, {trained[:12]} trained here")
        theirs = read_result(archived[cell.id]).get("environment") or {}
        notices |= {f"{k}: {theirs[k]} archived, {v} here" for k, v in here_environment.items()
                    if k in theirs and theirs[k] != v}  # what an older version did not record goes unsaid
    if mismatches:
        shown = "\n  ".join(mismatches[:10])
        stays = (f" (the archive's shared stages installed above stay: {', '.join(installed)})" if installed
                 else "")
        raise InputError(f"the archive's cells were computed from other inputs than this machine has "
                         f"({len(mismatches)} differences):\n  {shown}\nno cell was imported{stays}; run the grid into "
                         "another --output_dir without --import_results to start it afresh here (the archive "
                         "carries the encoders, statistics and embeddings; the data and the policies of cells it "
                         "lacks are computed here, and other CPUs may compute them otherwise)")
    for note in sorted(notices):
        print(f"[experiment] note: the imported cells ran with other code, settings or CPU ({note}); their inputs' "
              "digests are the same", flush=True)
    for cell in chosen:
        _copy_cell(archived[cell.id], runner.cell_dir(cell))
    if chosen:  # through the running session's timing where there is one (its heartbeat writes the same file)
        if merge_timing is not None:
            merge_timing(archive / TIMING)
        else:
            merge_timing_files(archive / TIMING, runner.root / TIMING)
    print(f"[experiment] imported {len(chosen)} finished cells from {archive}", flush=True)
    return len(chosen)
