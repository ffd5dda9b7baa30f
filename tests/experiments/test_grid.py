"""Grid files: expansion into cells, strict keys, TOML and YAML alike."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest
import yaml

from robomutual.errors import InputError
from robomutual.experiments.grid import load_grid, parse_grid, read_grid_file
from robomutual.experiments.methods import BUILTIN_METHODS
from tests.experiments.conftest import TINY_GRID


def _grid(**extra):
    return {"name": "g", "seeds": [0, 1], "cells": [
        {"train": "visual", "eval": ["text", "visual"], "method": ["robomutual", "no_collapse"]},
        {"train": "text", "eval": "text", "method": "synthetic"}], **extra}


def test_cells_are_the_product_of_each_block_times_seeds():
    grid = parse_grid(_grid())
    assert len(grid.cells) == (2 * 2 + 1) * 2
    ids = {c.id for c in grid.cells}
    assert "ambiguous/no_collapse/train-visual/eval-visual/seed-1" in ids
    assert "ambiguous/synthetic/train-text/eval-text/seed-0" in ids
    # cells that differ only in their eval modality share one training
    assert len({c.training_id for c in grid.cells}) == (2 + 1) * 2


def test_repeated_cells_are_counted_once():
    data = _grid()
    data["cells"].append({"train": "visual", "eval": "text", "method": "robomutual"})
    assert len(parse_grid(data).cells) == 10


def test_toml_and_yaml_give_the_same_grid(tmp_path):
    toml_text = """name = "g"\nseeds = [0, 1]\n[policy]\nsteps = 7\nprofile = "cpu"\n[methods.mine]\ncollapse = "delete"
delete_k = 3\n[[cells]]\ntrain = "visual"\neval = ["text", "visual"]\nmethod = ["robomutual", "mine"]\n"""
    (tmp_path / "g.toml").write_text(toml_text)
    (tmp_path / "g.yaml").write_text(yaml.safe_dump({
        "name": "g", "seeds": [0, 1], "policy": {"steps": 7, "profile": "cpu"},
        "methods": {"mine": {"collapse": "delete", "delete_k": 3}},
        "cells": [{"train": "visual", "eval": ["text", "visual"], "method": ["robomutual", "mine"]}]}))
    a, b = load_grid(tmp_path / "g.toml"), load_grid(tmp_path / "g.yaml")
    assert a.cells == b.cells and len(a.cells) == 8
    assert a.policy.steps == b.policy.steps == 7
    assert a.methods["mine"].gap.collapse == "delete" and a.methods["mine"].gap.delete_k == 3


@pytest.mark.parametrize("change, message", [
    ({"sedes": [0]}, "sedes"),
    ({"cells": [{"train": "visual", "eval": "txt", "method": "robomutual"}]}, "txt"),
    ({"cells": [{"train": "audio", "eval": "text", "method": "robomutual"}]}, "audio"),
    ({"cells": [{"train": "visual", "eval": "text", "method": "robomutal"}]}, "robomutal"),
    ({"cells": [{"train": "visual", "eval": "text", "method": "synthetic"}]}, "train must be 'text'"),
    ({"cells": [{"train": "visual", "eval": "text", "methods": "robomutual"}]}, "methods"),
    ({"policy": {"profile": "cpu", "widht": 3}}, "widht"),
    ({"eval": {"episode": 3}}, "episode"),
    ({"suites": ["libero_nowhere"]}, "libero_nowhere"),
    ({"methods": {"m": {"collapse": "squash"}}}, "squash"),
    ({"captions": {"captioner": "openai"}}, "base_url"),
])
def test_bad_grids_fail_naming_the_bad_value(change, message):
    with pytest.raises(InputError, match=message):
        parse_grid({**_grid(), **change})


def test_builtin_grids_parse_and_cover_every_builtin_method():
    for name in ("builtin", "builtin_cpu"):
        grid = load_grid(f"grids/{name}.toml")
        assert len(grid.seeds) == 3
        assert {c.method for c in grid.cells} == set(BUILTIN_METHODS)
        main = [c for c in grid.cells if c.method in ("robomutual", "no_collapse", "narrow", "synthetic")]
        episodes = {c.episodes or grid.eval.episodes for c in main}
        assert len({c.seed for c in main}) == 3 and min(episodes) * 10 >= 100  # claims 1-2: 3 seeds x >= 100
        ablations = [c for c in grid.cells if c not in main]
        assert all(len({a.seed for a in ablations if a.method == m}) >= 2 for m in {a.method for a in ablations})
        assert all((c.episodes or grid.eval.episodes) * 10 >= 60 for c in ablations)  # claim 3: >= 60 per cell
        assert {(c.train, c.eval) for c in grid.cells} >= {("visual", "text"), ("text", "visual")}


def test_libero_grid_needs_datasets_and_reads_the_paper_settings():
    with pytest.raises(InputError, match=r"datasets\.libero_goal"):
        parse_grid({**_grid(), "suites": ["libero_goal"]})
    grid = load_grid("grids/libero_paper.toml")
    assert grid.policy.steps_for("visual") == 100000 and grid.policy.steps_for("text") == 50000
    assert grid.encoder.pretrained and grid.eval.success == "last" and grid.eval.episodes == 10
    assert {c.suite for c in grid.cells} == {"libero_goal", "libero_object", "libero_spatial", "libero_90",
                                             "libero_10"}


@pytest.mark.parametrize("change, message", [
    ({"policy": {"steps_by_train": {"audio": 3}}}, "audio"),
    ({"eval": {"success": "first"}}, "first"),
    ({"encoder": {"steps": 0, "narrow_overrides": {"visaul": "resnet18"}}}, "visaul"),
])
def test_more_bad_settings_fail_naming_the_value(change, message):
    with pytest.raises(InputError, match=message):
        parse_grid({**_grid(), **change})


def test_steps_zero_uses_the_configured_encoder_without_pretraining(tmp_path):
    from robomutual.encoders.multimodal import MultimodalEncoder
    from robomutual.experiments.runner import GridRunner

    grid = parse_grid({**_grid(), "encoder": {"visual": "small-cnn", "image_size": 32, "small_cnn_width": 8,
                                              "steps": 0, "narrow_overrides": {"small_cnn_width": 16}}})
    runner = GridRunner(grid, tmp_path, threads=1, show_progress=False)
    broad = MultimodalEncoder.load(runner.encoder_dir("broad"))
    narrow = MultimodalEncoder.load(runner.encoder_dir("narrow"))
    assert broad.config.small_cnn_width == 8 and narrow.config.small_cnn_width == 16
    assert not (tmp_path / "shared" / "encoders" / "broad" / "checkpoints").exists()  # nothing was trained


def test_builtin_grids_pretrain_with_the_quickstarts_encoder_recipe():
    """The grids' resolved pretraining settings equal the quickstart's recipe in every field a recipe sets (the
    grids spell them out so that their archived encoders stay reproducible whatever the defaults become)."""
    from dataclasses import fields

    from robomutual.pretrain.train import PRETRAIN_RECIPES, PretrainConfig
    from robomutual.quickstart import QuickstartConfig

    quickstart = PretrainConfig(recipe=QuickstartConfig().pretrain_recipe)
    names = {f.name for f in fields(PretrainConfig)}
    for path in ("grids/builtin.toml", "grids/builtin_cpu.toml"):
        pretrain = load_grid(path).encoder.pretrain
        assert set(pretrain) <= names, path  # every key is a PretrainConfig field
        assert set(PRETRAIN_RECIPES["scratch"]) <= set(pretrain), path
        resolved = PretrainConfig(**pretrain)
        for key in PRETRAIN_RECIPES["scratch"]:
            assert getattr(resolved, key) == getattr(quickstart, key), (path, key)


def test_a_block_may_set_its_own_seeds_and_episodes():
    grid = parse_grid({"name": "g", "seeds": [0, 1, 2], "eval": {"episodes": 10, "early_stop": True}, "cells": [
        {"train": "visual", "eval": "text", "method": "robomutual"},
        {"train": "visual", "eval": "text", "method": "delete", "seeds": [0, 1], "episodes": 6}]})
    by_id = {c.id: c for c in grid.cells}
    assert len(grid.cells) == 3 + 2
    assert [by_id[f"ambiguous/robomutual/train-visual/eval-text/seed-{s}"].episodes for s in (0, 1, 2)] == [None] * 3
    assert {by_id[f"ambiguous/delete/train-visual/eval-text/seed-{s}"].episodes for s in (0, 1)} == {6}
    assert "ambiguous/delete/train-visual/eval-text/seed-2" not in by_id
    assert grid.eval.early_stop
    with pytest.raises(InputError, match=r"robomutual/train-visual/eval-text/seed-0 is in two blocks"):
        parse_grid({"name": "g", "cells": [{"eval": "text"}, {"eval": "text", "episodes": 6}]})
    with pytest.raises(InputError, match="episodes=0"):
        parse_grid({"name": "g", "cells": [{"eval": "text", "episodes": 0}]})
    with pytest.raises(InputError, match="early_stop"):
        parse_grid({"name": "g", "eval": {"early_stop": True, "success": "last"}, "cells": [{"eval": "text"}]})
    with pytest.raises(InputError, match=r"early_fraction=1\.5"):
        parse_grid({"name": "g", "policy": {"early_fraction": 1.5}, "cells": [{"eval": "text"}]})


def test_a_labelled_train_is_partially_labelled_training_with_its_fraction():
    from robomutual.experiments.plan import cell_policy_config

    grid = parse_grid({"name": "g", "policy": {"ema": 0.9999, "ema_power": 0.75},
                       "cells": [{"train": ["visual", "labelled:0.1", "text"], "eval": "text"}]})
    configs = {c.train: cell_policy_config(grid, c) for c in grid.cells}
    assert (configs["labelled:0.1"].train_modality, configs["labelled:0.1"].text_fraction) == ("labelled", 0.1)
    assert (configs["visual"].train_modality, configs["visual"].text_fraction) == ("visual", 1.0)
    assert (grid.policy.ema, grid.policy.ema_power) == (0.9999, 0.75)
    assert len({c.training_id for c in grid.cells}) == 3  # each fraction is its own policy
    for bad in ("labelled:1.5", "labelled:some", "partial"):
        with pytest.raises(InputError, match=re.escape(f"train={bad!r}")):
            parse_grid({"name": "g", "cells": [{"train": bad, "eval": "text"}]})
    for same in (["text", "labelled:1"], ["visual", "labelled:0.0"], ["labelled:0.1", "labelled:0.10"]):
        with pytest.raises(InputError, match="the same share of labelled demos"):
            parse_grid({"name": "g", "cells": [{"train": same, "eval": "text"}]})
    parse_grid({"name": "g", "cells": [{"train": "labelled:0.1", "eval": "text", "method": ["robomutual", "narrow"]}]})


def test_eval_variants_are_the_wrong_control_and_projection_of_the_same_policy():
    from robomutual.experiments.plan import cell_eval_config

    grid = parse_grid({"name": "g", "cells": [{"train": "visual", "eval": ["text", "text:bank", "paraphrase:paired",
                                                                           "visual:wrong", "blind"]}]})
    configs = {c.eval: cell_eval_config(grid, c, policy="p") for c in grid.cells}
    got = {ev: (cfg.prompt, cfg.control, cfg.projection.mode) for ev, cfg in configs.items()}
    assert got == {"text": ("text", "matched", "none"), "text:bank": ("text", "matched", "bank"),
                   "paraphrase:paired": ("paraphrase", "matched", "paired"), "visual:wrong": ("visual", "wrong", "none"),
                   "blind": ("visual", "blind", "none")}
    assert len({c.training_id for c in grid.cells}) == 1  # the variants need no policy of their own
    for bad in ("blind:bank", "text:nearest", "text:", "audio"):
        with pytest.raises(InputError, match=re.escape(f"eval={bad!r}")):
            parse_grid({"name": "g", "cells": [{"eval": bad}]})


SHIPPED_GRIDS = sorted(Path(__file__).resolve().parents[2].glob("grids/*.toml")) + \
    sorted(Path(__file__).resolve().parents[2].glob("examples/grids/*.toml"))


@pytest.mark.parametrize("path", SHIPPED_GRIDS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_shipped_grid_plans(path):
    """Every grid file in grids/ and examples/grids/ plans: each stage's and cell's configs build (the LIBERO
    grid's synthetic cells once failed only when run: the offline captioner cannot name LIBERO's tasks)."""
    from robomutual.experiments.plan import plan_grid

    grid = load_grid(path)
    plan = plan_grid(grid)
    assert sorted(c for cells in plan.groups.values() for c in cells) == sorted(c.id for c in grid.cells)
    assert plan.stages


def test_plan_refuses_cells_that_cannot_run_and_prints_without_working(tmp_path, capsys):
    from robomutual.cli import main
    from robomutual.experiments.plan import plan_grid

    libero = load_grid("grids/libero_paper.toml")
    offline = parse_grid({**read_grid_file("grids/libero_paper.toml"), "captions": {"captioner": "retrieval"}})
    with pytest.raises(InputError, match="no caption phrasings"):
        plan_grid(offline)
    assert plan_grid(libero).inputs["weights/DecisionNCE-T.pth"] is False  # listed, not required, on this machine
    grid = tmp_path / "g.toml"
    grid.write_text(TINY_GRID.format(data=tmp_path / "data"))
    assert main(["experiment", str(grid), "--plan", f"--output_dir={tmp_path / 'out'}"]) == 0
    out = capsys.readouterr().out
    assert "shared stages" in out and "training groups" in out
    assert not (tmp_path / "out").exists() and not (tmp_path / "data").exists()  # nothing generated or written
    # projected visual prompts of a text policy, the prompts being its training demos: refused before training
    data = read_grid_file("grids/libero_paper.toml")
    projected = parse_grid({**data, "cells": [{"train": "text", "eval": "visual:bank"}]})
    with pytest.raises(InputError, match="projected visual prompts of a policy trained on text"):
        plan_grid(projected)
    # with prompt demos given, the plan passes it on: evaluation checks by fingerprints that they are held out
    held_out = {**data["data"], "prompt_datasets": {s: d for s, d in data["data"]["datasets"].items()}}
    plan_grid(parse_grid({**data, "data": held_out, "cells": [{"train": "text", "eval": "visual:bank"}]}))


@pytest.mark.parametrize("launcher, message", [
    ({"stage_cpus": 0}, r"stage_cpus=0 must be a number, > 0"),
    ({"stage_gpus": -1}, r"stage_gpus=-1 must be"),
    ({"stage_cpus": "8"}, r"stage_cpus='8' must be a number"),
    ({"slurm": {"stages": {"timeout": 30}}}, r"\[launcher.slurm.stages\]: unknown keys \['timeout'\]"),
    ({"slurm": {"stages": {"setup": "module load cuda"}}}, r"\[launcher.slurm.stages\]: .*setup a list"),
    ({"slurm": {"stages": 30}}, r"\[launcher.slurm.stages\] must be a table"),
    ({"ray": {"runtime_env": "pip install robomutual"}}, r"runtime_env='pip install robomutual' must be a table"),
    ({"ray": {"runtime_env": {"env_vars": {"OMP_NUM_THREADS": 1}}}}, r"env_vars=\{'OMP_NUM_THREADS': 1\}.*strings"),
    ({"ray": {"runtim_env": {}}}, r"\[launcher.ray\]: unknown keys \['runtim_env'\]"),
])
def test_bad_stage_and_ray_launcher_settings_fail_naming_the_value(launcher, message):
    with pytest.raises(InputError, match=message):
        parse_grid({**_grid(), "launcher": launcher})


def test_the_stage_jobs_resources_and_template_are_its_own():
    """The stage job takes stage_cpus / stage_gpus (default: a group's), never a group's cpus_per_task and
    gpus_per_node; [launcher.slurm.stages] changes the group template's fields, merging additional_parameters."""
    default = parse_grid({**_grid(), "launcher": {"num_cpus": 4, "num_gpus": 0.5}}).launcher
    assert default.stage_resources() == (4, 0.5)
    spec = parse_grid({**_grid(), "launcher": {
        "num_cpus": 4, "num_gpus": 1, "stage_cpus": 16, "stage_gpus": 0,
        "slurm": {"partition": "gpu", "cpus_per_task": 4, "gpus_per_node": 1, "timeout_min": 90,
                  "setup": ["source .venv/bin/activate"], "additional_parameters": {"account": "robots", "qos": "high"},
                  "stages": {"timeout_min": 600, "mem_gb": 64, "additional_parameters": {"qos": "long"}}},
        "ray": {"runtime_env": {"working_dir": ".", "env_vars": {"MUJOCO_GL": "egl"}}}}}).launcher
    assert spec.stage_resources() == (16, 0)
    stage = spec.stage_slurm()
    assert (stage.partition, stage.timeout_min, stage.mem_gb, stage.setup) == ("gpu", 600, 64, ["source .venv/bin/activate"])
    assert stage.cpus_per_task is None and stage.gpus_per_node is None  # from stage_cpus, stage_gpus
    assert stage.additional_parameters == {"account": "robots", "qos": "long"}
    assert spec.slurm.timeout_min == 90 and spec.slurm.additional_parameters["qos"] == "high"  # the groups' unchanged
    assert spec.ray.runtime_env == {"working_dir": ".", "env_vars": {"MUJOCO_GL": "egl"}}


def test_a_suite_plans_only_the_stages_of_its_own_selected_cells(tmp_path):
    """A selection need not be every suite x method: with ambiguous's robomutual cells and mt10's narrow ones, each
    suite embeds with (and fits statistics for) its own cells' encoder only, as GridRunner computes them (the
    stage job fails when the plan lists a stage the runner never marks)."""
    from robomutual.experiments.plan import plan_grid, select_cells

    text = TINY_GRID.format(data=tmp_path / "data").replace('name = "tiny"', 'name = "tiny"\nsuites = ["ambiguous", "mt10"]')
    grid = parse_grid(tomllib.loads(text))
    cells = select_cells(grid.cells, "ambiguous/robomutual/*,mt10/narrow/*")
    markers = {s.marker for s in plan_grid(grid, cells).stages}
    embedded = {m for m in markers if "/embeddings_" in m}
    assert embedded == {"shared/ambiguous/embeddings_broad.done.json", "shared/mt10/embeddings_narrow.done.json"}
    assert {"shared/encoders/broad/done.json", "shared/encoders/narrow/done.json"} <= markers
    everything = {s.marker for s in plan_grid(grid).stages}
    assert "shared/mt10/embeddings_broad.done.json" in everything - markers


def test_only_selects_a_training_group_by_the_id_plan_and_import_only_print(tmp_path):
    """``--import_only`` tells the user to run the groups it lists with ``--only``: a group id must select exactly
    that training's evaluation cells, and a name that matches nothing names both id forms."""
    from robomutual.experiments.plan import select_cells

    grid = parse_grid(tomllib.loads(TINY_GRID.format(data=tmp_path / "data")))
    group = grid.cells[0].training_id
    chosen = select_cells(grid.cells, group)
    assert chosen and {c.id for c in chosen} == {c.id for c in grid.cells if c.training_id == group}
    assert len({c.training_id for c in grid.cells}) > 1 and len(chosen) < len(grid.cells)
    with pytest.raises(InputError, match="training groups like"):
        select_cells(grid.cells, "nowhere/*")
    # a pattern that matches cell ids selects those cells only, not the trainings whose ids it also matches
    visual_seed0 = select_cells(grid.cells, "*visual/seed-0")
    assert visual_seed0 and {c.eval for c in visual_seed0} == {"visual"} and {c.seed for c in visual_seed0} == {0}
