"""A grid's finished cells as a small folder to keep (in git, say), and a grid resumed from one elsewhere.

A grid can outlive the machine it started on: the claims grid takes 7.5-28 h on a 2-core machine, and its folder
(datasets, encoders, policies: GBs) does not travel. What its claims are computed from does: each cell's
``result.json`` and its episodes (``eval/eval_info.json``), a few kB per cell.

    robomutual archive outputs/experiment/builtin_cpu --to=results/builtin_cpu          # finished cells + report
    robomutual experiment grids/builtin_cpu.toml --import_results=results/builtin_cpu  # elsewhere: resume

An archive also carries the grid's shared stages downstream of the data (``shared/``: the encoders' weights,
their gap statistics, the embedding caches, the captions; tens of MB), because pretraining does not reproduce
across CPU models (their kernels sum floats in other orders: an encoder pretrained on an AMD EPYC differed from
the same grid's on an Intel Xeon, though their demos were equal). The data (GBs; it did reproduce) is regenerated.

Importing is strict. Every cell records a content digest of each input it was computed from (training demos,
prompt demos, encoder weights, embedding cache, gap statistics, policy weights). The importing run installs the
carried stages where its grid folder lacks them (refusing where it has other ones), regenerates the rest and
copies an archived cell in only where the digests of its shared inputs equal the ones here; where a policy with
archived cells is retrained here (for cells the archive lacks), the runner refuses to evaluate it unless its
weights equal the archived cells' policy. So a grid's cells are never a silent mix of two pipelines (another
machine's floating point, another library version); a mismatch names the input.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
from safetensors import safe_open

from robomutual.errors import InputError
from robomutual.experiments.grid import load_grid
from robomutual.experiments.layout import (
    CELL_FILES,
    CELLS,
    DATA_MARKERS,
    GRID_INFO,
    GRID_SOURCE,
    SHARED,
    TIMING,
    finished_cells,
    read_result,
    recorded_grid_files,
    unlike_grids,
)
from robomutual.experiments.timing import merge_timing
from robomutual.runs import RunConfig

DIGESTED_SUFFIXES = (".safetensors", ".hdf5")


@dataclass
class ArchiveConfig(RunConfig):
    # Short name for the run; part of the output folder's name.
    name: str = "archive"
    # A grid folder of `robomutual experiment` (also accepted as the first positional argument).
    grid_dir: str | None = None
    # Where the archive is written (created; cells already there are replaced by the grid folder's).
    to: str | None = None


def _canonical(value: object) -> object:
    """A JSON-able form of an object array's items (vlen strings read back as bytes or str)."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "backslashreplace")
    if isinstance(value, list | tuple):
        return [_canonical(v) for v in value]
    if isinstance(value, np.ndarray):
        return _canonical(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def _hash_array(h: hashlib._Hash, name: str, array: np.ndarray) -> None:
    if isinstance(array, h5py.Empty):
        h.update(f"{name}|empty|{array.dtype}|".encode())
        return
    array = np.asarray(array)
    h.update(f"{name}|{array.dtype.str}|{array.shape}|".encode())
    if array.dtype.kind == "O":  # the bytes of an object array are pointers: hash what they point to
        h.update(json.dumps(_canonical(array.tolist()), default=str).encode())
    else:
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
                _hash_array(h, f"{name}@{key}", item.attrs[key])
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


def _bytes_digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def content_digest(path: str | Path) -> str:
    """sha256 of what an HDF5 or safetensors file holds (any other file: of its bytes). Of a folder: of its
    top-level HDF5 and safetensors files where it has any (a dataset's per-task files, a checkpoint's weights and
    statistics; not its configs, which name paths, nor its optimizer state), else of every file under it by
    relative path (a user's LeRobot dataset: parquet, videos, metadata; given, not regenerated, so its bytes
    are stable)."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix in DIGESTED_SUFFIXES)
        if not files:
            files = sorted(p for p in path.rglob("*") if p.is_file())
        if not files:
            raise InputError(f"{path} is an empty folder: there is nothing to take a digest of")
        h = hashlib.sha256()
        for f in files:
            h.update(f"{f.relative_to(path).as_posix()}:{content_digest(f)}\n".encode())
        return h.hexdigest()
    if not path.is_file():
        raise InputError(f"cannot take a content digest of {path}: no such file or folder")
    if path.suffix == ".hdf5":
        return _hdf5_digest(path)
    if path.suffix == ".safetensors":
        return _safetensors_digest(path)
    return _bytes_digest(path)


# the shared stages an archive does not carry: the data, regenerated where it is imported
# what an encoder stage keeps beside its weights (encoder/): how it was pretrained and its loss history
ENCODER_RECORDS = ("config.json", "history.jsonl")


def carried_stages(shared: Path) -> dict[str, list[str]]:
    """The finished shared stages an archive carries, as paths relative to ``shared``: marker -> the stage's files.
    Every stage but the data: an encoder (``encoders/<kind>/done.json``: its ``encoder/`` folder and its records,
    not the pretraining checkpoints), and each ``<name>.safetensors`` with its ``<name>.done.json`` (gap
    statistics, embeddings, captions)."""
    if not shared.is_dir():
        return {}
    stages = {}
    for marker in sorted(shared.rglob("*done.json")):
        if marker.name in DATA_MARKERS:
            continue
        if marker.name == "done.json":  # an encoder: its weights, and its pretraining config and loss history
            folder = marker.parent
            files = [p for p in (folder / "encoder").rglob("*") if p.is_file() and p.suffix != ".tmp"]
            files += [folder / n for n in ENCODER_RECORDS if (folder / n).is_file()]
        else:
            files = [marker.with_name(marker.name.removesuffix(".done.json") + ".safetensors")]
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise InputError(f"the shared stage of {marker} is finished but its files are missing: {missing}")
        stages[marker.relative_to(shared).as_posix()] = sorted(f.relative_to(shared).as_posix() for f in files)
    return stages


def _atomic_copy(source: Path, destination: Path) -> None:
    """Copy a file through a tmp file beside its destination: a copy killed midway leaves no partial file."""
    destination.parent.mkdir(parents=True, exist_ok=True)
    tmp = destination.with_name(destination.name + ".tmp")
    shutil.copyfile(source, tmp)
    tmp.replace(destination)


def _weights_differ(ours: Path, theirs: Path, files: list[str]) -> list[str]:
    """Which of a stage's weight and statistics files (safetensors) hold other values in ``theirs``."""
    return [f for f in files if f.endswith(".safetensors") and (theirs / f).is_file()
            and content_digest(ours / f) != content_digest(theirs / f)]


def _copy_stages(source: Path, target: Path, stages: dict[str, list[str]]) -> None:
    """Copy shared stages, each file atomically, every stage's files before any marker, and the encoders'
    markers before the markers of what was computed from them: a copy killed midway never leaves a stage that
    looks finished, nor embeddings that look finished beside an encoder still to be pretrained."""
    upstream_first = sorted(stages, key=lambda m: (not m.startswith("encoders/") or not m.endswith("/done.json"), m))
    for name in [f for m in upstream_first for f in stages[m]] + upstream_first:
        _atomic_copy(source / name, target / name)


def install_carried_stages(stages_dir: Path, shared: Path) -> list[str]:
    """Put the carried stages of an archive (its ``shared/`` folder, ``stages_dir``) into a grid folder's ``shared``
    where it lacks them; the markers of the stages installed. A stage the folder already finished must hold the
    same weights and statistics, or nothing is installed (a grid folder never mixes an encoder of one machine with
    embeddings of another)."""
    stages = carried_stages(stages_dir)
    finished_here = {m: _weights_differ(stages_dir, shared, files) for m, files in stages.items()
                     if (shared / m).is_file()}
    differ = [f"{marker}: {', '.join(files)}" for marker, files in finished_here.items() if files]
    if differ:
        raise InputError(f"this grid folder's shared stages differ from the archive's ({'; '.join(differ)}): "
                         "nothing was imported; import into a fresh --output_dir, where the archive's stages are "
                         "installed instead of computed")
    missing = {m: files for m, files in stages.items() if not (shared / m).is_file()}
    _copy_stages(stages_dir, shared, missing)
    return sorted(missing)


def environment(threads: int) -> dict[str, object]:
    """What else a cell's numbers depend on: the code and library versions, torch's threads (the order of float
    sums) and the CPU. Recorded per cell; an import lists the differences (digests decide what may be imported)."""
    import importlib.metadata
    import subprocess

    versions = {}
    for package in ("robomutual", "torch", "mujoco", "metaworld", "numpy"):
        try:
            versions[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            versions[package] = None
    try:  # the commit, where the package runs from a git checkout
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                                text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    from robomutual.runtime import cpu_model, native_bf16

    # the CPU too: a float sum's order depends on its SIMD width, and a grid resumed across machines has cells
    # from several (the report names each cell's)
    return {**versions, "commit": commit, "threads": threads, "native_bf16": native_bf16(), "cpu": cpu_model()}


def _check_complete(cell_dir: Path) -> None:
    missing = [str(cell_dir / n) for n in CELL_FILES if not (cell_dir / n).is_file()]
    if missing:
        raise InputError(f"the cell {cell_dir} is incomplete ({', '.join(missing)} missing): nothing was copied")


def _copy_cell(source: Path, target: Path) -> None:
    """A cell's files, episodes first and result.json last (atomically): a copy killed midway leaves no cell
    that looks finished."""
    _check_complete(source)
    for name in reversed(CELL_FILES):
        _atomic_copy(source / name, target / name)


def _inputs(cell_dir: Path) -> dict | None:
    return read_result(cell_dir).get("inputs")


def _conflicts(ours: dict[str, dict], theirs: dict[str, dict]) -> list[str]:
    """Pairs of cells that cannot come from one pipeline: of one suite with other demos, or of one suite and
    method with another encoder, embedding cache or statistics (ids -> recorded inputs)."""
    out = []
    for a, inputs_a in ours.items():
        suite_a, method_a = a.split("/")[:2]
        for b, inputs_b in theirs.items():
            suite_b, method_b = b.split("/")[:2]
            if suite_a != suite_b:
                continue
            names = ("demos", "prompt_demos") if method_a != method_b else \
                ("demos", "prompt_demos", "encoder", "embeddings", "gap_stats")
            out += [f"{a} and {b}: {n}" for n in names if inputs_a.get(n) != inputs_b.get(n)]
            if out:
                return out
    return out


def _note_partial_groups(grid_file: Path, archived: set[str]) -> None:
    """Say which policies have only some of their cells archived: an import on another CPU model retrains such a
    policy for the rest, and refuses it, as its weights differ from the ones the archived cells were evaluated with."""
    groups: dict[str, list[str]] = {}
    for cell in load_grid(grid_file).cells:
        groups.setdefault(cell.training_id, []).append(cell.id)
    partial = sorted(g for g, ids in groups.items() if 0 < len(archived & set(ids)) < len(ids))
    if partial:
        print(f"[archive] note: {len(partial)} policies have only some of their cells archived ({', '.join(partial)}): "
              "elsewhere their other cells need the same policy retrained bit for bit, which another CPU model "
              "does not do; finish their cells and archive again", flush=True)


def export_archive(root: str | Path, dest: str | Path) -> Path:
    """Copy a grid folder's finished cells (result + episodes), its grid file, timing, the shared stages'
    markers and the carried stages (``carried_stages``) into ``dest``, and write the report there (``dest`` is
    itself a folder `robomutual report` reads). Cells ``dest`` already holds stay, if they come from the same
    pipeline (the digests of their inputs, and the same carried stages)."""
    from robomutual.experiments.report import write_report

    root, dest = Path(root), Path(dest)
    cells = finished_cells(root)
    if not cells:
        raise InputError(f"{root} has no finished cells (no cells/**/result.json) to archive")
    sources = recorded_grid_files(root)
    if not sources:
        raise InputError(f"{root} has no {GRID_SOURCE}/: it is not a grid folder of `robomutual experiment`")
    ids = {c.relative_to(root / CELLS).as_posix(): c for c in cells}
    kept = {c.relative_to(dest / CELLS).as_posix(): c for c in finished_cells(dest)} if dest.is_dir() else {}
    kept = {k: v for k, v in kept.items() if k not in ids}
    if kept:
        recorded = dest / GRID_SOURCE / sources[0].name
        # every grid file either folder was run with must be the same experiment (a folder may hold several)
        if not recorded.is_file() or any(unlike_grids(dest, grid) for grid in sources):
            raise InputError(f"{dest} holds cells of another grid than {root}: archive into another --to")
        conflicts = _conflicts({k: _inputs(v) or {} for k, v in kept.items()},
                               {k: _inputs(v) or {} for k, v in ids.items()})
        if conflicts:
            raise InputError(f"{dest} holds cells computed from other inputs than {root}'s ({conflicts[0]} differ); "
                             "archive into another --to, or remove those cells from it")
    for cell in ids.values():
        _check_complete(cell)
    stages = carried_stages(root / SHARED)
    for stale in (SHARED, GRID_SOURCE) if not kept else ():
        if (dest / stale).is_dir():  # no cell of dest's stays: neither may its stages or grid files (they would mix)
            shutil.rmtree(dest / stale)
    if kept:  # the archive's cells keep their carried stages: the grid folder's must be the same ones
        differ = [m for m, files in stages.items()
                  if (dest / SHARED / m).is_file() and _weights_differ(root / SHARED, dest / SHARED, files)]
        if differ:
            raise InputError(f"{dest} carries other shared stages than {root} ({', '.join(differ)}): archive into "
                             "another --to, or remove its cells")
    for cell_id, cell in ids.items():
        _copy_cell(cell, dest / CELLS / cell_id)
    shutil.copytree(root / GRID_SOURCE, dest / GRID_SOURCE, dirs_exist_ok=True)
    if (root / GRID_INFO).is_file():
        shutil.copyfile(root / GRID_INFO, dest / GRID_INFO)
    _copy_stages(root / SHARED, dest / SHARED, stages)
    _note_partial_groups(sources[0], set(ids) | set(kept))
    merge_timing(root / TIMING, dest / TIMING)
    # what the shared stages recorded (caption accuracy, what the gap statistics were fitted on, seconds)
    for marker in (root / SHARED).rglob("*done.json") if (root / SHARED).is_dir() else []:
        target = dest / "shared_markers" / marker.relative_to(root / SHARED)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(marker, target)
    write_report(dest)
    return dest


def archive(cfg: ArchiveConfig) -> Path:
    if not cfg.grid_dir or not cfg.to:
        raise InputError("a grid folder and a destination are required: "
                         "`robomutual archive outputs/experiment/<grid name> --to=results/<grid name>`")
    path = export_archive(cfg.grid_dir, cfg.to)
    print(f"archive -> {path} ({len(finished_cells(path))} cells; report: {path / 'report.md'})")
    return path
