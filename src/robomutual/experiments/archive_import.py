"""``robomutual experiment --import_results=<archive>``: an archive's finished cells copied into a grid folder, once
this machine is shown to compute the same inputs (above the runner, whose stages regenerate them). The source may
also be another grid folder, and of another grid with the same settings; a grid folder brings its trained policies
too."""

from __future__ import annotations

import json
import shutil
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
    TRAIN_DONE,
    finished_cells,
    read_result,
    recorded_grid_files,
    trained_policy,
    unlike_grids,
    write_json,
)
from robomutual.experiments.runner import GridRunner
from robomutual.experiments.timing import merge_timing as merge_timing_files


def _digest_differences(cell_id: str, recorded: dict, here: dict[str, str]) -> list[str]:
    """The inputs whose digest here is not the one the archived cell recorded, one line each."""
    return [f"{cell_id}: {name} {recorded.get(name, 'missing')[:12]} archived, {digest[:12]} here"
            for name, digest in here.items() if recorded.get(name) != digest]


def _check_archived_grid(archive: Path, grid_file: Path) -> bool:
    """Refuse an archive (or grid folder) unless every grid file it was run with is ``grid_file``'s grid or another
    grid with the same settings but for its name, cells, seeds, launcher and episodes (whose common cells are the
    same experiment: said, then imported like the grid's own). Whether it holds another grid's results."""
    recorded = recorded_grid_files(archive)
    if not recorded:
        raise InputError(f"{archive} is not an archive or grid folder (no {GRID_SOURCE}/ grid file in it)")
    # a folder two grids wrote into holds some cells of each: every one must be this grid's experiment
    if unlike := unlike_grids(archive, grid_file):
        raise InputError(f"{archive} holds results of {', '.join(unlike)}: another version of the grid in "
                         f"{grid_file}, or a grid whose data, encoder, policy, methods or evaluation settings are not "
                         "those of this grid (or which asked a cell both grids name with more episodes than this grid does): "
                         "its cells are other experiments than this grid's; run without --import_results")
    others = [p.name for p in recorded if p.name != grid_file.name]
    if others:
        print(f"[experiment] note: {archive} holds results of another grid ({', '.join(others)}) with this grid's "
              "settings (only the name, cells, seeds, launcher or episodes differ): the cells both grids name are "
              "imported", flush=True)
    return bool(others)


def _carried_policy(source: Path, cell: Cell) -> Path | None:
    """The cell's trained policy in ``source`` where it holds one: a grid folder does, an archive never does."""
    return trained_policy(source / CELLS / cell.training_id)


def _copy_policy(source: Path, target: Path, paths: dict[str, str], policy: str,
                 digest: Callable[[Path], str]) -> None:
    """Copy a finished training folder's ``train/`` (its kept checkpoint, config and loss history) into ``target``,
    through a tmp folder renamed when whole and its digest is ``policy``, then its marker, which names the copy's
    checkpoint and the source: a copy killed midway leaves no policy that looks trained (a ``train/`` already whole
    here, from a copy killed before its marker, only gets the marker). The checkpoint's config gets this folder's
    ``paths`` (encoder, embeddings, dataset), which evaluation's checks read; the policy's digest holds its weights,
    not its config."""
    def with_paths(train: Path) -> None:
        config = train / "checkpoints" / "last" / "config.json"
        meta = json.loads(config.read_text())
        config.write_text(json.dumps({**meta, **{k: v for k, v in paths.items() if k in meta}}, indent=2) + "\n")

    if not (target / "train").exists():
        tmp = target / "train.import.tmp"
        if tmp.exists():  # a killed copy's remains
            shutil.rmtree(tmp)
        target.mkdir(parents=True, exist_ok=True)
        shutil.copytree(source / "train", tmp, symlinks=True)  # checkpoints/last: a link to the kept step's folder
        last = tmp / "checkpoints" / "last"
        outside = not last.resolve().is_relative_to(tmp.resolve())  # an absolute link: still the source's files
        if outside or (copied := digest(last)) != policy:  # or the source changed while it was copied
            shutil.rmtree(tmp)
            why = ("its checkpoints/last links out of its folder" if outside
                   else f"the copy has policy digest {copied[:12]}, not the {policy[:12]} its cells record")
            raise InputError(f"the copy of {source / 'train'} is not a policy of its own ({why}): nothing was "
                             "imported for it")
        tmp.rename(target / "train")
    with_paths(target / "train")  # also a whole copy from a killed import, which still names the source's paths
    marker = json.loads((source / TRAIN_DONE).read_text())
    write_json(target / TRAIN_DONE, {**marker, "checkpoint": str(target / "train" / "checkpoints" / "last"),
                                     "imported_from": str(source)})


def _not_begun_or_same(runner: GridRunner, cell: Cell, policy: str) -> bool:
    """Whether this folder has not begun the cell's training, or holds its whole copy of ``policy`` unmarked."""
    train = runner.training_dir(cell) / "train"
    return not train.exists() or ((train / "checkpoints" / "last").is_dir()
                                  and runner.digest(train / "checkpoints" / "last") == policy)


def import_archive(runner: GridRunner, archive: str | Path, cells: list[Cell], grid_file: str | Path,
                   merge_timing: Callable[[Path], None] | None = None, stages: str | Path | None = None) -> int:
    """Copy into ``runner``'s grid folder the archived cells among ``cells`` that it has not finished, after
    checking that the archive holds this grid and that the data regenerated here has the archived digests, then
    installing the archive's carried stages where the folder lacks them, checking that every imported cell's shared
    inputs have the digests this machine has, and that its policy is the one its siblings here (finished cells, a
    trained policy) have. Where ``archive`` is a grid folder holding an imported cell's trained policy with the
    digest the cell records, and this folder has not begun that training, the policy is copied too, so the
    training's other cells are evaluated without retraining. Returns how many cells were imported; imports nothing
    where anything differs (and installs no stage where the data differs). ``merge_timing`` merges the archive's
    timing.json into the folder's (default: directly)."""
    archive, grid_file = Path(archive), Path(grid_file)
    another_grid = _check_archived_grid(archive, grid_file)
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
    notices_policy: set[str] = set()  # trainings begun here, whose source policy is not copied
    policies: dict[str, tuple[Cell, Path]] = {}  # training id -> a cell of it, the source's trained policy folder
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
        if policy is None:
            mismatches.append(f"{cell.id}: records no policy digest (an archive from before they existed)")
            continue
        siblings = runner.sibling_cells(cell)
        siblings += [archived[c.id] for c in chosen if c.training_id == cell.training_id]
        for sibling in siblings:
            other = (read_result(sibling).get("inputs") or {}).get("policy")
            if other is not None and other != policy:
                mismatches.append(f"{cell.id}: policy {policy[:12]} archived, {other[:12]} in {sibling}")
        if runner.trained(cell):
            trained = runner.digest(runner.training_dir(cell) / "train" / "checkpoints" / "last")
            if trained != policy:
                mismatches.append(f"{cell.id}: policy {policy[:12]} archived, {trained[:12]} trained here")
        elif (carried_policy := _carried_policy(archive, cell)) is not None:
            if (carried := runner.digest(carried_policy)) != policy:
                mismatches.append(f"{cell.id}: policy {policy[:12]} archived, {carried[:12]} in {carried_policy}")
            elif _not_begun_or_same(runner, cell, policy):
                policies[cell.training_id] = cell, carried_policy.parents[2]
            else:  # a training begun here resumes, and must reproduce the policy its imported cells record
                notices_policy.add(cell.training_id)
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
    if notices_policy:
        print(f"[experiment] note: the source's trained policies of {', '.join(sorted(notices_policy))} are not "
              "copied: this folder has begun those trainings, which resume here (their policies must be the imported "
              "cells' ones)", flush=True)
    for note in sorted(notices):
        print(f"[experiment] note: the imported cells ran with other code, settings or CPU ({note}); their inputs' "
              "digests are the same", flush=True)
    for cell, source in policies.values():
        _copy_policy(source, runner.training_dir(cell), {
            "encoder_dir": str(runner.policy_encoder_dir(cell)),
            "embeddings": str(runner.embeddings(cell.suite, runner.embedding_kind(cell))),
            "dataset": str(runner.data(cell.suite).demos)}, recorded_inputs[cell.id]["policy"], runner.digest)
    if policies:
        print(f"[experiment] imported {len(policies)} trained policies (their cells' other evaluations need no "
              f"training here): {', '.join(sorted(policies))}", flush=True)
    for cell in chosen:
        _copy_cell(archived[cell.id], runner.cell_dir(cell))
    # through the running session's timing where there is one (its heartbeat writes the same file); another grid's
    # sessions also ran cells this grid does not have, so its report's wall time would not be this grid's
    if chosen and not another_grid:
        if merge_timing is not None:
            merge_timing(archive / TIMING)
        else:
            merge_timing_files(archive / TIMING, runner.root / TIMING)
    print(f"[experiment] imported {len(chosen)} finished cells from {archive}", flush=True)
    return len(chosen)
