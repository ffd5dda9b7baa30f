"""A tiny grid end to end, killed midway and resumed: finished cells are skipped, the rest completes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from robomutual.cli import main
from robomutual.experiments.captions import caption_vocabulary
from robomutual.runtime import cpu_model
from tests.experiments.conftest import TINY_GRID
from tests.experiments.conftest import finished_results as _results


def test_tiny_grid_killed_then_resumed(tmp_path, capsys):
    grid = tmp_path / "tiny.toml"
    grid.write_text(TINY_GRID.format(data=tmp_path / "data"))
    out = tmp_path / "grid"
    env = {**os.environ, "ROBOMUTUAL_THREADS": "1"}
    process = subprocess.Popen([sys.executable, "-m", "robomutual.cli", "experiment", str(grid),
                                f"--output_dir={out}", "--progress=false"], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    while not _results(out) if out.exists() else True:
        assert process.poll() is None, process.stderr.read().decode()[-2000:]
        assert time.monotonic() < deadline, "no cell finished within 300 s"
        time.sleep(0.2)
    process.send_signal(signal.SIGKILL)
    process.wait()
    before = _results(out)
    assert 1 <= len(before) < 8, "the kill should land after the first cell and before the last"

    assert main(["experiment", str(grid), f"--output_dir={out}", "--progress=false", "--threads=1"]) == 0
    log = capsys.readouterr().out
    assert f"8 cells: {len(before)} finished, {8 - len(before)} to run" in log
    after = _results(out)
    assert len(after) == 8
    for path, text in before.items():
        assert after[path] == text, f"{path} was redone after the restart"
    for text in after.values():
        result = json.loads(text)
        assert result["success_any"]["n"] == 2  # 2 tasks x 1 episode
        assert "--only=" in result["command"] and result["id"] in result["command"]
        assert result["environment"]["cpu"] == cpu_model()  # the CPU each cell ran on, named in the report

    # the synthetic cell trained on captions, none of which is a suite instruction
    captions = json.loads((out / "shared" / "ambiguous" / "embeddings_captioned.done.json").read_text())
    assert captions["captions_equal_to_a_suite_instruction"] == 0 and len(captions["captions"]) == 4
    assert set(captions["captions"].values()) <= set(caption_vocabulary("ambiguous"))  # held-out phrasings
    assert set(captions["caption_accuracy_per_task"]) == {"drawer-open", "drawer-close"}
    assert 0.0 <= captions["caption_accuracy"] <= 1.0
    # each policy's gap statistics were fitted on its encoder's corpus, never on the suite's demos or texts; the
    # synthetic-caption policy's on its captioned embeddings (visual goals + captions: no real instruction)
    shared = out / "shared"
    for stats, training, fitted_on in (
            (shared / "encoders" / "broad" / "gap_stats_corpus.safetensors", "robomutual/train-visual",
             "corpus_mt50_policycam_32px"),
            (shared / "encoders" / "narrow" / "gap_stats_corpus.safetensors", "narrow/train-text",
             "button-press_demo.hdf5"),
            (shared / "ambiguous" / "gap_stats_captioned.safetensors", "synthetic/train-text",
             "embeddings_captioned.safetensors")):
        assert json.loads(stats.with_suffix(".done.json").read_text())["fitted_on"][0].endswith(fitted_on)
        config = json.loads((out / "cells" / "ambiguous" / training / "seed-0" / "train" / "config.json").read_text())
        assert config["config"]["gap_stats"] == str(stats)
        assert config["config"]["early_fraction"] == 0.0  # the grid's default (the built-in grids set 0.25)

    report = (out / "report.md").read_text()
    assert "# Experiment `tiny`" in report and "8 of 8 cells finished" in report
    cell_rows = [line for line in report.split("## Cells")[1].splitlines() if line.startswith("| ambiguous/")]
    assert len(cell_rows) == 8 and all(f"| {cpu_model()} |" in line for line in cell_rows)
    # per task, pooled over seeds, recomputed here from the episodes themselves
    per_task = report.split("## Per task")[1].split("## Cells")[0]
    rows = {line.split(" | ")[0].lstrip("| "): line for line in per_task.splitlines() if line.startswith("| ") and
            " / " in line and not line.startswith("| method")}
    assert len(rows) == 4
    episodes = [ep for f in sorted((out / "cells" / "ambiguous" / "narrow" / "train-text" / "eval-visual").glob(
        "seed-*/eval/eval_info.json")) for ep in json.loads(f.read_text())["per_episode"]]
    expected = [f"{100 * sum(bool(e['success_any']) for e in episodes if e['task'] == t) / sum(e['task'] == t for e in episodes):.0f}"
                for t in ("drawer-close", "drawer-open")]
    assert rows["narrow / text / visual"].rstrip(" |").split(" | ")[1:] == ["2", *expected]
    assert "| `robomutual`" in report and "ambiguous/narrow/train-text/eval-visual/seed-1" in report
    for name in ("main.png", "ablations.png"):
        assert (out / name).stat().st_size > 5000, name
    aggregates = json.loads((out / "results.json").read_text())["aggregates"]
    assert {(a["method"], a["train"], a["eval"], a["n"]) for a in aggregates} == {
        ("robomutual", "visual", "text", 2), ("robomutual", "visual", "visual", 2),
        ("narrow", "text", "visual", 2), ("synthetic", "text", "text", 2)}

    # a finished grid runs nothing, and `robomutual report` rebuilds the same report from the folder
    assert main(["experiment", str(grid), f"--output_dir={out}", "--progress=false"]) == 0
    assert "8 cells: 8 finished, 0 to run" in capsys.readouterr().out
    assert all(len(list(p.glob("0*"))) == 1 for p in (out / "cells").rglob("checkpoints"))  # pruned
    (out / "report.md").unlink()
    assert main(["report", str(out)]) == 0
    rebuilt = (out / "report.md").read_text()
    cells = [text.split("## Cells")[1].split("## Runs of the grid")[0] for text in (rebuilt, report)]
    assert cells[0] == cells[1]
    # each run of the grid is listed with its machine: the killed one, the resumed one and now the one that ran nothing
    runs = [line for line in rebuilt.split("## Runs of the grid")[1].splitlines() if line.startswith("| 20")]
    assert len(runs) == 3 and all("not recorded" not in line and "cores" in line for line in runs)


def test_a_changed_grid_file_is_refused_for_an_existing_folder(tmp_path, capsys):
    grid = tmp_path / "g.toml"
    grid.write_text('name = "g"\n[[cells]]\ntrain = "visual"\neval = "text"\nmethod = "robomutual"\n')
    out = tmp_path / "out"
    (out / "grid_source").mkdir(parents=True)
    (out / "grid_source" / "g.toml").write_text("name = 'another version'\n")
    assert main(["experiment", str(grid), f"--output_dir={out}"]) == 1
    assert "different version" in capsys.readouterr().err


def test_prune_keeps_only_the_last_checkpoint(tmp_path):
    from robomutual.checkpointing import save_checkpoint
    from robomutual.experiments.runner import prune_checkpoints

    for step in (1, 2, 3):
        save_checkpoint(tmp_path, step, lambda folder, s=step: (folder / "weights").write_text(str(s)))
    prune_checkpoints(tmp_path / "checkpoints")
    left = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert left == ["000003", "last"] and (tmp_path / "checkpoints" / "last" / "weights").read_text() == "3"


def _tiny_grid(tmp_path, only: str):
    """The tiny grid file, its folder, and the command that runs the cells matching ``only``."""
    grid = tmp_path / "tiny.toml"
    grid.write_text(TINY_GRID.format(data=tmp_path / "data"))
    out = tmp_path / "grid"
    return grid, out, ["experiment", str(grid), f"--output_dir={out}", "--progress=false", "--threads=1",
                       f"--only={only}"]


def _forbid_training(monkeypatch) -> None:
    """From here on, a policy trained again (instead of kept) fails the test."""
    from robomutual.experiments import runner as runner_module

    def train_again(cfg):
        raise AssertionError("the policy was trained again instead of kept")

    monkeypatch.setattr(runner_module, "train", train_again)


def test_more_episodes_reevaluate_with_the_kept_policy(tmp_path, capsys, monkeypatch):
    """A grid asked for more episodes per task re-evaluates its finished cells with their kept policies (training
    again would fail here); asked for fewer, it is another grid and refused."""
    grid, out, run = _tiny_grid(tmp_path, "ambiguous/robomutual/train-visual/eval-text/seed-0")
    assert main(run) == 0
    cell = out / "cells" / "ambiguous" / "robomutual" / "train-visual" / "eval-text" / "seed-0"
    first = json.loads((cell / "result.json").read_text())
    assert first["episodes_per_task"] == 1
    grid.write_text(grid.read_text().replace("[eval]\nepisodes = 1", "[eval]\nepisodes = 2"))
    _forbid_training(monkeypatch)
    capsys.readouterr()
    assert main(run) == 0
    assert "evaluated again with 2 episodes per task (it has 1); its trained policy is kept" in capsys.readouterr().out
    second = json.loads((cell / "result.json").read_text())
    assert second["episodes_per_task"] == 2 and second["inputs"]["policy"] == first["inputs"]["policy"]
    episodes = json.loads((cell / "eval" / "eval_info.json").read_text())["per_episode"]
    assert len(episodes) == 2 * len({e["task"] for e in episodes})
    assert main(run) == 0 and "evaluated again" not in capsys.readouterr().out  # now finished
    grid.write_text(grid.read_text().replace("[eval]\nepisodes = 2", "[eval]\nepisodes = 1"))
    assert main(run) == 1 and "different version" in capsys.readouterr().err


class _Embedded(Exception):
    """Raised by the stand-in for the encoder's work: the device was seen, nothing more is needed."""


def test_the_stages_embed_on_the_device_the_runner_resolves(tiny_data, tmp_path, monkeypatch):
    """A stage job given GPUs embeds on one (issue 42): each stage that runs the encoder moves it to the device
    `resolve_device` gives for the runner's setting. The device here is torch's `meta` (no data, no compute), so
    a stage that ignored it would show the CPU."""
    import torch

    import robomutual.experiments.runner as runner_module
    from robomutual.encoders.multimodal import MultimodalEncoder
    from robomutual.experiments.grid import parse_grid
    from robomutual.experiments.runner import GridRunner

    episodes = str(tiny_data["episodes"])
    grid = parse_grid({"name": "g", "seeds": [0], "data": {"datasets": {"ambiguous": episodes}, "corpus": episodes},
                       "encoder": {"visual": "small-cnn", "image_size": 32, "small_cnn_width": 8, "steps": 0,
                                   "narrow_overrides": {"small_cnn_width": 16}},
                       "cells": [{"train": "text", "eval": "text", "method": ["robomutual", "synthetic"]}]})
    runner = GridRunner(grid, tmp_path, threads=1, show_progress=False)
    runner.embeddings("ambiguous", "broad")  # the captions stage reads it (embedded for real: nothing patched yet)
    runner.device = "cuda:3"  # what the stages below must ask for (the patched resolver gives `meta` for it)
    asked, seen = [], []

    def resolve(name):
        asked.append(name)
        return torch.device("meta")

    def encoder_at_work(*args, **kwargs):
        encoder = next(a for a in (*args, *kwargs.values()) if isinstance(a, MultimodalEncoder))
        seen.append({p.device.type for p in encoder.parameters()} | {encoder.pixel_mean.device.type})
        raise _Embedded

    monkeypatch.setattr(runner_module, "resolve_device", resolve)
    for name in ("embed_dataset", "retrieval_captions"):
        monkeypatch.setattr(runner_module, name, encoder_at_work)
    stages = {"embeddings": lambda: runner.embeddings("ambiguous", "narrow"),
              "gap statistics": lambda: runner.gap_stats("ambiguous", "broad"),
              "captions": lambda: runner.embeddings("ambiguous", "captioned")}
    for stage, run in stages.items():
        with pytest.raises(_Embedded):
            run()
        assert asked[-1:] == ["cuda:3"] and seen[-1:] == [{"meta"}], (stage, asked, seen)
    assert len(seen) == len(stages)


def test_added_eval_variants_run_with_the_kept_policy_and_reach_the_report(tmp_path, monkeypatch):
    """Cells added to a grid as projected prompts or a wrong control are evaluated with the finished cell's policy
    (no training: it would fail here), with the projection or control their name says, and reported beside it."""
    grid, out, run = _tiny_grid(tmp_path, "ambiguous/robomutual/train-visual/*/seed-0")
    assert main(run) == 0
    grid.write_text(grid.read_text() + '\n[[cells]]\ntrain = "visual"\neval = ["text:bank", "visual:wrong"]\n'
                    'method = "robomutual"\n')
    _forbid_training(monkeypatch)
    assert main(run) == 0
    cells = out / "cells" / "ambiguous" / "robomutual" / "train-visual"
    saved = {ev: json.loads((cells / f"eval-{ev}" / "seed-0" / "eval" / "config.json").read_text())["config"]
             for ev in ("text", "text:bank", "visual:wrong")}
    assert [(c["prompt"], c["control"], c["projection"]["mode"]) for c in saved.values()] == [
        ("text", "matched", "none"), ("text", "matched", "bank"), ("visual", "wrong", "none")]
    report = (out / "report.md").read_text()
    assert "visual -> text:bank" in report and "visual -> visual:wrong" in report
