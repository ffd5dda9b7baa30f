"""Run folders, saved configs and thread settings."""

from __future__ import annotations

import datetime as dt
import json

import pytest
import torch

from robomutual.runs import RunConfig, make_run_dir
from robomutual.runtime import configure_threads


def test_run_dir_layout_and_saved_config(tmp_path):
    cfg = RunConfig(name="my run/1", output_root=tmp_path, seed=7)
    run_dir = make_run_dir("gap fit", cfg, now=dt.datetime(2026, 12, 13, 9, 5, 1))
    assert run_dir == tmp_path / "gap_fit" / "2026-12-13" / "09-05-01_my-run-1"
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["verb"] == "gap fit" and saved["config"]["seed"] == 7


def test_unwritable_output_dir_fails_clearly(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ValueError, match="pass a writable --output_dir"):
        make_run_dir("gap fit", RunConfig(output_dir=blocker / "sub"))


def test_threads_from_argument_and_environment(monkeypatch):
    before = torch.get_num_threads()
    try:
        assert configure_threads(1) == 1 and torch.get_num_threads() == 1
        monkeypatch.setenv("ROBOMUTUAL_THREADS", "2")
        assert configure_threads() == 2 and torch.get_num_threads() == 2
        monkeypatch.setenv("ROBOMUTUAL_THREADS", "two")
        with pytest.raises(ValueError, match="'two' is not an integer"):
            configure_threads()
        with pytest.raises(ValueError, match="threads=0"):
            configure_threads(0)
    finally:
        torch.set_num_threads(before)
