"""Shared by the experiment tests: a grid small enough to run end to end in seconds on a CPU."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

# 8 cells (3 methods, 2 seeds) on 2 tasks with 2 demos each; `{data}` is the data_root
TINY_GRID = """
name = "tiny"
seeds = [0, 1]
data_root = "{data}"

[data]
num_demos = 2
prompt_demos = 1
corpus_demos = 2
image_size = 32
workers = 0
tasks = ["drawer-open", "drawer-close"]
corpus_tasks = ["drawer-open", "button-press"]

[encoder]
visual = "small-cnn"
image_size = 32
small_cnn_width = 8
steps = 3
batch_size = 4
bf16 = false
channels_last = false
narrow_tasks = ["button-press"]

[policy]
profile = "custom"
image_size = 32
chunk = 4
mlp_width = 64
mlp_blocks = 1
diffusion_steps = 5
ddim_steps = 3
time_dim = 32
bf16 = false
channels_last = false
steps = 2
batch_size = 4

[eval]
episodes = 1
max_steps = 3
workers = 0

[[cells]]
train = "visual"
eval = ["text", "visual"]
method = "robomutual"

[[cells]]
train = "text"
eval = "visual"
method = "narrow"

[[cells]]
train = "text"
eval = "text"
method = "synthetic"
"""


def finished_results(out: Path) -> dict[str, str]:
    """Each finished cell's result.json (path under the grid folder -> text)."""
    return {str(p.relative_to(out)): p.read_text() for p in sorted((out / "cells").rglob("result.json"))}


@pytest.fixture
def local_time_not_utc(monkeypatch):
    """This process on a machine whose local time is 5 hours behind UTC."""
    monkeypatch.setenv("TZ", "EST+5")
    time.tzset()
    yield
    monkeypatch.undo()
    time.tzset()
