"""`robomutual experiment grid.toml --status`: a grid folder's stages, cells and SLURM jobs, from its files alone.

The folder is laid out by hand (markers, results, a checkpoint, a failure record, job records), so nothing runs;
squeue and sacct are stand-ins on PATH.
"""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

import pytest
import yaml

from robomutual.cli import main
from robomutual.experiments.grid import load_grid
from tests.experiments.conftest import TINY_GRID

SEED0 = "ambiguous/robomutual/train-visual/seed-0"
SEED1 = "ambiguous/robomutual/train-visual/seed-1"
NARROW0 = "ambiguous/narrow/train-text/seed-0"


def _write(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def _tree(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p): (p.lstat().st_mtime_ns, p.lstat().st_size) for p in sorted(root.rglob("*"))}


@pytest.fixture
def grid_folder(tmp_path) -> tuple[Path, Path]:
    """The tiny grid (8 cells, 2 episodes per task asked) and a folder where it stands half done."""
    data = tomllib.loads(TINY_GRID.format(data=tmp_path / "data"))
    data["eval"]["episodes"] = 2
    grid_file = tmp_path / "tiny.yaml"
    grid_file.write_text(yaml.safe_dump(data))
    root = tmp_path / "out"
    (root / "grid_source").mkdir(parents=True)
    (root / "grid_source" / grid_file.name).write_text(grid_file.read_text())
    _write(root / "shared" / "ambiguous" / "data.done.json", {})
    _write(root / "shared" / "corpus.done.json", {})
    cells = root / "cells"
    _write(cells / SEED0 / "train.done.json", {"seconds": 1})
    _write(cells / SEED0.replace("seed-0", "eval-text/seed-0") / "result.json", {"episodes_per_task": 2})
    (cells / SEED0.replace("seed-0", "eval-visual/seed-0") / "eval").mkdir(parents=True)  # an evaluation killed midway
    checkpoints = cells / SEED1 / "train" / "checkpoints"
    (checkpoints / "000001").mkdir(parents=True)
    (checkpoints / "last").symlink_to("000001")
    _write(cells / NARROW0 / "failed.json", {"cell": "ambiguous/narrow/train-text/eval-visual/seed-0", "error": "boom"})
    # evaluated with fewer episodes than the grid asks now
    _write(cells / "ambiguous/synthetic/train-text/eval-text/seed-1" / "result.json", {"episodes_per_task": 1})
    return grid_file, root


def _states(out: str) -> dict[str, str]:
    """cell id -> the state --status printed for it."""
    states = {}
    for line in out.splitlines():
        words = line.split()
        for i, word in enumerate(words):
            if word.startswith("ambiguous/") and "/eval-" in word:
                states[word] = " ".join(words[:i])
    return states


def _slurm_tools(tmp_path: Path, squeue: str, sacct: str) -> Path:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    (bin_dir / "squeue").write_text(f"#!/bin/sh\nprintf '{squeue}'\n")
    (bin_dir / "sacct").write_text(f"#!/bin/sh\nprintf '{sacct}'\n")
    for tool in bin_dir.iterdir():
        tool.chmod(0o755)
    return bin_dir


def test_status_reports_each_stage_and_cell_from_their_files_and_writes_nothing(grid_folder, capsys):
    grid_file, root = grid_folder
    before = _tree(root)
    assert main(["experiment", str(grid_file), "--status", f"--output_dir={root}"]) == 0
    out = capsys.readouterr().out
    assert _tree(root) == before, "--status wrote into the grid folder"
    assert _states(out) == {
        "ambiguous/robomutual/train-visual/eval-text/seed-0": "finished",
        "ambiguous/robomutual/train-visual/eval-visual/seed-0": "trained",  # no result.json: not finished
        "ambiguous/robomutual/train-visual/eval-text/seed-1": "partial",
        "ambiguous/robomutual/train-visual/eval-visual/seed-1": "partial",
        "ambiguous/narrow/train-text/eval-visual/seed-0": "failed",
        "ambiguous/narrow/train-text/eval-visual/seed-1": "not started",
        "ambiguous/synthetic/train-text/eval-text/seed-0": "not started",
        "ambiguous/synthetic/train-text/eval-text/seed-1": "re-evaluate",
    }
    assert "cells: 1 finished, 1 re-evaluate, 1 failed, 1 trained, 2 partial, 2 not started" in out
    assert "last checkpoint is at step 1 of 2" in out and "evaluated with 1 episodes per task, 2 asked" in out
    stages = [line.split() for line in out.splitlines() if line.startswith("  ") and "shared/" in line]
    done = {words[-1] for words in stages if words[0] == "done"}
    assert done == {"shared/ambiguous/data.done.json", "shared/corpus.done.json"}
    # data, corpus; 2 encoders, their embeddings and statistics; captions and their statistics
    assert len(stages) == 10 and "shared stages: 2 of 10 done" in out
    assert "SLURM" not in out  # no job was ever submitted from this folder

    # finished means a result.json: without it the cell is not
    (root / "cells" / SEED0.replace("seed-0", "eval-text/seed-0") / "result.json").unlink()
    assert main(["experiment", str(grid_file), "--status", f"--output_dir={root}"]) == 0
    assert _states(capsys.readouterr().out)["ambiguous/robomutual/train-visual/eval-text/seed-0"] == "trained"


def test_status_selects_cells_with_only_and_needs_no_grid_folder(grid_folder, tmp_path, capsys):
    grid_file, root = grid_folder
    assert main(["experiment", str(grid_file), "--status", f"--output_dir={root}", "--only=ambiguous/narrow/*"]) == 0
    out = capsys.readouterr().out
    assert set(_states(out)) == {"ambiguous/narrow/train-text/eval-visual/seed-0",
                                 "ambiguous/narrow/train-text/eval-visual/seed-1"}
    assert "(2 of 8 cells selected)" in out and "encoder narrow" in out and "captions" not in out
    fresh = tmp_path / "never_run"
    assert main(["experiment", str(grid_file), "--status", f"--output_dir={fresh}"]) == 0
    out = capsys.readouterr().out
    assert "no grid folder yet" in out and set(_states(out).values()) == {"not started"} and not fresh.exists()
    assert main(["experiment", str(grid_file), "--status", "--detach", f"--output_dir={root}"]) == 1
    assert "--status reads the grid folder and runs nothing" in capsys.readouterr().err


def test_status_lists_the_recorded_slurm_jobs_with_their_state(grid_folder, tmp_path, capsys, monkeypatch):
    grid_file, root = grid_folder
    _write(root / "slurm" / "stage_job.json", {"job": "4242", "cells": 8})
    _write(root / "slurm" / "jobs.json", {SEED0: "4243_0", SEED1: "4243_1", NARROW0: "4243_2"})
    # squeue lists the jobs not ended; sacct the others (its steps, 4242.batch, are not jobs)
    bin_dir = _slurm_tools(tmp_path, squeue="4243_1 RUNNING\\n999 RUNNING\\n",
                           sacct="4242|COMPLETED\\n4242.batch|COMPLETED\\n4243_0|CANCELLED by 1000\\n")
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    assert main(["experiment", str(grid_file), "--status", f"--output_dir={root}"]) == 0
    out = capsys.readouterr().out
    jobs = {words[-2]: words[-1] for words in (line.split() for line in out.splitlines()) if words[-2:-1]
            and words[-2] in ("4242", "4243_0", "4243_1", "4243_2")}
    assert jobs == {"4242": "COMPLETED", "4243_0": "CANCELLED", "4243_1": "RUNNING", "4243_2": "unknown"}
    assert "shared stages" in next(line for line in out.splitlines() if "4242 " in line)

    monkeypatch.setenv("PATH", str(tmp_path / "empty"))  # neither squeue nor sacct
    assert main(["experiment", str(grid_file), "--status", f"--output_dir={root}"]) == 0
    out = capsys.readouterr().out
    assert "squeue and sacct are not on PATH" in out and "4243_0" in out


def test_a_recorded_failure_names_one_cell_only(grid_folder):
    # the failure record names the cell that failed; the group's other cells keep their own state
    from robomutual.experiments.runner import GridRunner
    from robomutual.experiments.status import cell_state

    grid_file, root = grid_folder
    grid = load_grid(grid_file)
    runner = GridRunner(grid, root)
    by_id = {c.id: c for c in grid.cells}
    assert cell_state(runner, by_id["ambiguous/narrow/train-text/eval-visual/seed-0"])[0] == "failed"
    _write(root / "cells" / SEED0 / "failed.json", {"cell": "ambiguous/robomutual/train-visual/eval-visual/seed-0"})
    assert cell_state(runner, by_id["ambiguous/robomutual/train-visual/eval-visual/seed-0"])[0] == "failed"
    assert cell_state(runner, by_id["ambiguous/robomutual/train-visual/eval-text/seed-0"])[0] == "finished"
