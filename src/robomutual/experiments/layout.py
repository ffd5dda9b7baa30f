"""The grid folder's layout: where each stage's marker and each cell's files live, and what a finished cell is.

    <grid folder>/grid_source/<grid file>     the version of the grid file the folder was run with
    <grid folder>/shared/...                  the shared stages (data, encoders, embedding caches, captions)
    <grid folder>/cells/<training id>/        one trained policy (train/, train.done.json, worker.json, failed.json)
    <grid folder>/cells/<cell id>/            one evaluation (eval/, result.json)

Every other module of ``experiments`` reads these paths from here (the runner computes into them, the launchers'
workers, the archive, the report and ``--status`` read them) instead of from the runner.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

from robomutual.errors import InputError
from robomutual.experiments.config import ExperimentConfig
from robomutual.experiments.grid import Cell, Grid, cell_episodes, parse_grid, read_grid_file

# The names inside a grid folder (and an archive, which keeps the same layout): every module reads them from here.
CELLS = "cells"
SHARED = "shared"
GRID_SOURCE = "grid_source"
GRID_INFO = "grid.json"
TIMING = "timing.json"
RESULT = "result.json"  # a cell's outcome, written last: the marker that it finished
EVAL_INFO = "eval/eval_info.json"  # its episodes (what the claims are computed from)
CELL_FILES = (RESULT, EVAL_INFO)  # what a finished cell is
TRAIN_DONE = "train.done.json"  # in a training folder: its policy is trained
POLICY_CHECKPOINT = "train/checkpoints/last"  # in a training folder: the trained policy
WORKER_RECORD = "worker.json"  # in a training folder: the worker that took the group (written first)
FAILURE_RECORD = "failed.json"  # in a training folder: the cell that failed and why


# The shared stages' files and markers, relative to the grid folder (the plan names them, the runner computes them).
DATA_DONE = "data.done.json"  # a suite's generated demos and prompt demos (they live under data_root)
CORPUS_MARKER = f"{SHARED}/corpus.done.json"  # the generated encoder corpus
CORPUS_GENERATION = f"{SHARED}/generation_corpus.json"  # what the corpus's generation recorded
DATA_MARKERS = (DATA_DONE, Path(CORPUS_MARKER).name)  # the data stages' marker names (an archive carries no data)


def data_marker(suite: str) -> str:
    return f"{SHARED}/{suite}/{DATA_DONE}"


def encoder_folder(kind: str) -> str:
    """The ``kind`` encoder's stage: its pretraining run, ``encoder/`` in it, and its marker ``done.json``."""
    return f"{SHARED}/encoders/{kind}"


def encoder_marker(kind: str) -> str:
    return f"{encoder_folder(kind)}/done.json"


def embeddings_file(suite: str, kind: str) -> str:
    return f"{SHARED}/{suite}/embeddings_{kind}.safetensors"


def gap_stats_on_suite(grid: Grid, kind: str) -> bool:
    """Whether ``kind`` policies' gap statistics are fitted on a suite's embeddings (synthetic captions, or a given
    encoder without a corpus) rather than once per encoder on its pretraining corpus (GridRunner.gap_stats)."""
    return kind == "captioned" or (grid.encoder.pretrained and not grid.data.corpus)


def gap_stats_file(grid: Grid, suite: str, kind: str) -> str:
    if gap_stats_on_suite(grid, kind):
        return f"{SHARED}/{suite}/gap_stats_{kind}.safetensors"
    return f"{encoder_folder(kind)}/gap_stats_corpus.safetensors"


def marker_of(stage_file: str | Path) -> str:
    """A file stage's marker: ``<name>.done.json`` beside ``<name>.safetensors``."""
    return Path(stage_file).with_suffix(".done.json").as_posix()


def finished_cells(root: Path) -> list[Path]:
    """The cell folders of ``root`` (a grid folder or an archive) with an outcome."""
    return sorted(p.parent for p in (root / CELLS).rglob(RESULT))


def trained_policy(training: Path) -> Path | None:
    """A training folder's policy checkpoint where the folder holds it trained (its marker and the checkpoint): a
    grid folder does, an archive never does."""
    checkpoint = training / POLICY_CHECKPOINT
    return checkpoint if (training / TRAIN_DONE).is_file() and checkpoint.is_dir() else None


def kept_policies(root: Path) -> set[tuple[str, str, str, int]]:
    """(suite, method, train, seed) of every policy ``root`` holds trained: what more episodes per task can
    re-evaluate without training again. An archive keeps none."""
    kept = set()
    for marker in (root / CELLS).glob(f"*/*/train-*/seed-*/{TRAIN_DONE}"):
        if trained_policy(marker.parent) is not None:
            suite, method, train, seed = marker.parent.relative_to(root / CELLS).parts
            kept.add((suite, method, train.removeprefix("train-"), int(seed.removeprefix("seed-"))))
    return kept


def read_result(cell_dir: Path) -> dict:
    return json.loads((cell_dir / RESULT).read_text())


def write_json(path: Path, data: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # a tmp file per process and thread: two writers of one record (a heartbeat, an import) never share one
    tmp = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    tmp.replace(path)  # atomic: a killed run never leaves a half-written marker


def once(marker: str | Path, work: Callable[[], dict]) -> dict:
    """Run ``work`` unless ``marker`` says it finished; the marker holds what it returned plus its seconds."""
    marker = Path(marker)
    if marker.is_file():
        return json.loads(marker.read_text())
    start = time.perf_counter()
    out = dict(work())
    out["seconds"] = time.perf_counter() - start
    write_json(marker, out)
    return out


class GridLayout:
    """The folders and records of one grid's run in ``root``."""

    def __init__(self, grid: Grid, root: Path) -> None:
        self.grid, self.root = grid, root
        self.shared = root / SHARED

    def training_dir(self, cell: Cell) -> Path:
        return self.root / CELLS / cell.training_id

    def cell_dir(self, cell: Cell) -> Path:
        return self.root / CELLS / cell.id

    def trained(self, cell: Cell) -> bool:
        """Whether the cell's policy finished training."""
        return (self.training_dir(cell) / TRAIN_DONE).is_file()

    def episodes_per_task(self, cell: Cell) -> int:
        return cell_episodes(self.grid, cell)

    def recorded_episodes(self, cell: Cell) -> int:
        """Episodes per task the cell's finished evaluation ran (its fewest over tasks)."""
        result = read_result(self.cell_dir(cell))
        if "episodes_per_task" in result:
            return int(result["episodes_per_task"])
        info = json.loads((self.cell_dir(cell) / EVAL_INFO).read_text())  # cells from before the field
        return min(Counter(episode["task"] for episode in info["per_episode"]).values())

    def finished(self, cell: Cell) -> bool:
        """Evaluated, with at least the episodes the grid asks of it now."""
        marker = self.cell_dir(cell) / RESULT
        return marker.is_file() and self.recorded_episodes(cell) >= self.episodes_per_task(cell)


def grid_folder(cfg: ExperimentConfig, grid: Grid) -> Path:
    return Path(cfg.output_dir) if cfg.output_dir is not None else Path(cfg.output_root) / "experiment" / grid.name


def same_grid(recorded: Path, current: Path, *, any_name: bool = False) -> bool:
    """Whether a grid file holds the grid a folder was run with: the same text, or the same settings but for the
    [launcher] table (where cells run changes none of their results), its cells (blocks and seeds may be added or
    removed) and its episodes, as long as no cell in both is evaluated with fewer episodes than before (a cell asked
    for more is evaluated again with its kept policy: more episodes need no retraining). With ``any_name``, also a
    grid of another name: a cell's results follow from its id and the grid's settings alone, so two grids with the
    same settings compute their common cells alike (what ``--import_results`` from another grid relies on)."""
    if recorded.read_text() == current.read_text():
        return True
    try:
        old, new = read_grid_file(recorded), read_grid_file(current)
        old_grid, new_grid = parse_grid(old, recorded), parse_grid(new, current)
    except Exception:  # a recorded copy that no longer parses is another version
        return False
    old_cells = {c.id: c.episodes or old_grid.eval.episodes for c in old_grid.cells}
    new_cells = {c.id: c.episodes or new_grid.eval.episodes for c in new_grid.cells}
    if any(new_cells[k] < v for k, v in old_cells.items() if k in new_cells):
        return False
    for data in (old, new):
        for key in ("launcher", "cells", "seeds") + (("name",) if any_name else ()):
            data.pop(key, None)
        data.get("eval", {}).pop("episodes", None)
    return old == new


def recorded_grid_files(root: Path) -> list[Path]:
    """The grid files a grid folder (or archive) was run with, kept in its ``grid_source/``."""
    return sorted(p for p in (root / GRID_SOURCE).glob("*") if p.suffix in (".toml", ".yaml", ".yml"))


def unlike_grids(root: Path, grid_file: str | Path) -> list[str]:
    """The grid files kept in ``root`` whose results are other experiments than ``grid_file``'s: its own file of
    another version, or another grid's whose settings differ (one of the same settings computes common cells
    alike: ``same_grid(..., any_name=True)``)."""
    grid_file = Path(grid_file)
    return [p.name for p in recorded_grid_files(root)
            if not same_grid(p, grid_file, any_name=p.name != grid_file.name)]


def check_same_grid(root: Path, grid_file: str) -> None:
    """Refuse a grid folder that holds results of another version of the grid file, or of another grid with other
    settings (whose cells of the same id are other experiments: ``--output_dir`` of another grid's folder)."""
    if unlike := unlike_grids(root, grid_file):
        raise InputError(f"{root} holds results of {', '.join(unlike)} (kept in {root / GRID_SOURCE}), a "
                         f"different version of {grid_file} or a grid with other settings; pass another "
                         "--output_dir or remove that folder")
