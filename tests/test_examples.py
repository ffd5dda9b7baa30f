"""The example grid files parse into the grids they describe (the client examples: tests/serving)."""

from __future__ import annotations

from pathlib import Path

import pytest

from robomutual.experiments.grid import load_grid

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.parametrize("name, launcher_gpus", [("slurm.toml", 1), ("ray.toml", 0.5)])
def test_example_grids_parse(name, launcher_gpus):
    grid = load_grid(EXAMPLES / "grids" / name)
    assert grid.launcher.num_gpus == launcher_gpus
    assert {c.method for c in grid.cells} == {"robomutual", "no_collapse", "narrow"}
    assert {c.eval for c in grid.cells} >= {"text", "visual", "blind"}
