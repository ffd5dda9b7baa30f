"""A grid's finished cells as a small folder to keep (in git, say), and a grid resumed from one elsewhere.

A grid can outlive the machine it started on: the claims grid takes ~7.5 h on a 2-core machine, and its folder
(datasets, encoders, policies: GBs) does not travel. What its claims are computed from does: each cell's
``result.json`` and its episodes (``eval/eval_info.json``), a few kB per cell.

    robomutual archive outputs/experiment/builtin_cpu --to=results/builtin_cpu          # finished cells + report
    robomutual experiment grids/builtin_cpu.toml --import_results=results/builtin_cpu  # elsewhere: resume

Importing is strict. Every cell records a content digest of each input it was computed from (training demos,
prompt demos, encoder weights, embedding cache, gap statistics, policy weights). The importing run regenerates
the shared stages and copies an archived cell in only where the digests of its shared inputs equal the
regenerated ones; where a policy with archived cells is retrained here (for cells the archive lacks), the runner
refuses to evaluate it unless its weights equal the archived cells' policy. So a grid's cells are never a silent
mix of two pipelines (another machine's floating point, another library version); a mismatch names the input.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import h5py
import numpy as np
import torch
from safetensors import safe_open

from robomutual.errors import InputError
from robomutual.runs import RunConfig

if TYPE_CHECKING:
    from robomutual.experiments.grid import Cell
    from robomutual.experiments.runner import GridRunner

# what a finished cell is, relative to its folder: its outcome and its episodes (the claims' input)
CELL_FILES = ("result.json", "eval/eval_info.json")
# the grid's own records, relative to the grid folder
GRID_FILES = ("grid.json", "timing.json")
DIGESTED_SUFFIXES = (".safetensors", ".hdf5")


@dataclass
class ArchiveConfig(RunConfig):
    name: str = "archive"
    # A grid folder of `robomutual experiment` (also accepted as the first positional argument).
    grid_dir: str | None = None
    # Where the archive is written (created; cells already there are replaced by the grid folder's).
    to: str | None = None


def _hash_array(h: hashlib._Hash, name: str, array: np.ndarray) -> None:
    h.update(f"{name}|{array.dtype.str}|{array.shape}|".encode())
    h.update(np.ascontiguousarray(array).tobytes())


def _hdf5_digest(path: Path) -> str:
    """Every dataset's name, dtype, shape and values, and every attribute, in sorted order (not the file's
    bytes, which hold HDF5's own bookkeeping)."""
    h = hashlib.sha256()
    with h5py.File(path, "r") as f:
        names = ["/"]
        f.visit(names.append)
        for name in sorted(names):
            item = f[name]
            for key in sorted(item.attrs):
                _hash_array(h, f"{name}@{key}", np.asarray(item.attrs[key]))
            if isinstance(item, h5py.Dataset):
                _hash_array(h, name, item[()])
    return h.hexdigest()


def _safetensors_digest(path: Path) -> str:
    """Every tensor's name, dtype, shape and values (not the header's metadata, which may name paths)."""
    h = hashlib.sha256()
    with safe_open(str(path), framework="pt") as f:
        for key in sorted(f.keys()):
            tensor = f.get_tensor(key).contiguous()
            h.update(f"{key}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
            h.update(tensor.flatten().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def content_digest(path: str | Path) -> str:
    """sha256 of what an HDF5 or safetensors file holds; of a folder: of its top-level HDF5 and safetensors files
    (a dataset's per-task files, a checkpoint's weights and statistics; not its configs, which name paths, nor
    its optimizer state)."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix in DIGESTED_SUFFIXES)
        if not files:
            raise InputError(f"{path} holds no {' / '.join(DIGESTED_SUFFIXES)} file to take a digest of")
        h = hashlib.sha256()
        for f in files:
            h.update(f"{f.name}:{content_digest(f)}\n".encode())
        return h.hexdigest()
    if path.suffix == ".hdf5":
        return _hdf5_digest(path)
    if path.suffix == ".safetensors":
        return _safetensors_digest(path)
    raise InputError(f"cannot take a content digest of {path}: only {DIGESTED_SUFFIXES} files and folders of them")


def finished_cells(root: Path) -> list[Path]:
    """The cell folders of ``root`` (a grid folder or an archive) with a result.json."""
    return sorted(p.parent for p in (root / "cells").rglob("result.json"))


def export_archive(root: str | Path, dest: str | Path) -> Path:
    """Copy a grid folder's finished cells (result + episodes), its grid file, timing and the shared stages'
    markers into ``dest``, and write the report there (``dest`` is itself a folder `robomutual report` reads)."""
    from robomutual.experiments.report import write_report

    root, dest = Path(root), Path(dest)
    cells = finished_cells(root)
    if not cells:
        raise InputError(f"{root} has no finished cells (no cells/**/result.json) to archive")
    if not (root / "grid_source").is_dir():
        raise InputError(f"{root} has no grid_source/: it is not a grid folder of `robomutual experiment`")
    for cell in cells:
        for name in CELL_FILES:
            source = cell / name
            if not source.is_file():
                raise InputError(f"{source} is missing: the cell {cell.relative_to(root / 'cells')} is incomplete")
            target = dest / cell.relative_to(root) / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, target)
    shutil.copytree(root / "grid_source", dest / "grid_source", dirs_exist_ok=True)
    for name in GRID_FILES:
        if (root / name).is_file():
            shutil.copyfile(root / name, dest / name)
    # what the shared stages recorded (caption accuracy, what the gap statistics were fitted on, seconds)
    for marker in (root / "shared").rglob("*done.json") if (root / "shared").is_dir() else []:
        target = dest / "shared_markers" / marker.relative_to(root / "shared")
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(marker, target)
    write_report(dest)
    return dest


def _merge_timing(archive: Path, root: Path) -> None:
    """The archive's grid sessions join the grid folder's (each once), so the report's wall time covers both."""
    source, target = archive / "timing.json", root / "timing.json"
    if not source.is_file():
        return
    sessions = json.loads(target.read_text())["sessions"] if target.is_file() else []
    for session in json.loads(source.read_text())["sessions"]:
        if session not in sessions:
            sessions.append(session)
    target.write_text(json.dumps({"sessions": sessions}, indent=2) + "\n")


def import_archive(runner: GridRunner, archive: str | Path, cells: list[Cell], grid_file: str | Path) -> int:
    """Copy into ``runner``'s grid folder the archived cells among ``cells`` that it has not finished, after
    checking that the archive holds this grid and that every imported cell's shared inputs have the digests this
    machine regenerates. Returns how many cells were imported."""
    from robomutual.experiments.runner import same_grid

    archive = Path(archive)
    sources = sorted((archive / "grid_source").glob("*")) if (archive / "grid_source").is_dir() else []
    if not sources:
        raise InputError(f"{archive} is not an archive of `robomutual archive` (no grid_source/ in it)")
    if not same_grid(sources[0], Path(grid_file)):
        raise InputError(f"{archive} holds results of another version of the grid (kept in {sources[0]}) than "
                         f"{grid_file}; run without --import_results, or with the archive of this grid")
    archived = {c.relative_to(archive / "cells").as_posix(): c for c in finished_cells(archive)}
    chosen = [c for c in cells if c.id in archived and not (runner.cell_dir(c) / "result.json").is_file()]
    mismatches = []
    for cell in chosen:
        recorded = json.loads((archived[cell.id] / "result.json").read_text()).get("inputs")
        if recorded is None:
            raise InputError(f"{archived[cell.id]}/result.json records no input digests (an archive from before "
                             "they existed): its cells cannot be checked against this machine's, so none is imported")
        runner.trained_policy(cell, shared_only=True)  # the shared stages, regenerated here where missing
        here = runner.shared_input_digests(cell)
        mismatches += [f"{cell.id}: {name} {recorded.get(name, 'missing')[:12]} archived, {digest[:12]} here"
                       for name, digest in here.items() if recorded.get(name) != digest]
    if mismatches:
        shown = "\n  ".join(mismatches[:10])
        raise InputError(f"the archive's cells were computed from other inputs than this machine regenerates "
                         f"({len(mismatches)} differences):\n  {shown}\nnothing was imported; run the grid into "
                         "another --output_dir without --import_results to start it afresh here")
    for cell in chosen:
        for name in CELL_FILES:
            target = runner.cell_dir(cell) / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(archived[cell.id] / name, target)
    if chosen:
        _merge_timing(archive, runner.root)
    print(f"[experiment] imported {len(chosen)} finished cells from {archive}", flush=True)
    return len(chosen)


def archive(cfg: ArchiveConfig) -> Path:
    if not cfg.grid_dir or not cfg.to:
        raise InputError("a grid folder and a destination are required: "
                         "`robomutual archive outputs/experiment/<grid name> --to=results/<grid name>`")
    path = export_archive(cfg.grid_dir, cfg.to)
    print(f"archive -> {path} ({len(finished_cells(path))} cells; report: {path / 'report.md'})")
    return path
