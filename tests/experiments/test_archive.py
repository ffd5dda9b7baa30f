"""Archives of finished cells: content digests, export, import on a 'fresh machine' (data regenerated), and the
refusals when the archive's inputs are not the ones this machine produces."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from robomutual.cli import main
from robomutual.errors import InputError
from robomutual.experiments.archive import content_digest
from tests.experiments.conftest import TINY_GRID
from tests.experiments.conftest import finished_results as _results


def _write_h5(path, values, chunks=None, attr="a"):
    with h5py.File(path, "w") as f:
        g = f.create_group("data/demo_0")
        g.attrs["instruction"] = attr
        g.create_dataset("actions", data=values, chunks=chunks, compression="gzip" if chunks else None)


def test_digests_see_values_not_file_layout(tmp_path):
    values = np.arange(24, dtype=np.float32).reshape(6, 4)
    _write_h5(tmp_path / "a.hdf5", values)
    _write_h5(tmp_path / "b.hdf5", values, chunks=(2, 4))  # another layout, compressed: the same content
    assert content_digest(tmp_path / "a.hdf5") == content_digest(tmp_path / "b.hdf5")
    changed = values.copy()
    changed[3, 1] += 1e-6
    _write_h5(tmp_path / "c.hdf5", changed)
    _write_h5(tmp_path / "d.hdf5", values, attr="b")
    digests = {content_digest(tmp_path / f"{n}.hdf5") for n in "acd"}
    assert len(digests) == 3  # a value or an attribute changes the digest

    weights = {"w": torch.randn(3, 2).to(torch.bfloat16), "b": torch.zeros(2)}
    save_file(weights, str(tmp_path / "x.safetensors"), metadata={"path": "/somewhere"})
    save_file(weights, str(tmp_path / "y.safetensors"), metadata={"path": "/elsewhere"})
    assert content_digest(tmp_path / "x.safetensors") == content_digest(tmp_path / "y.safetensors")
    save_file({**weights, "b": torch.tensor([0.0, 1e-7])}, str(tmp_path / "z.safetensors"))
    assert content_digest(tmp_path / "z.safetensors") != content_digest(tmp_path / "x.safetensors")

    # a folder: its top-level weights and datasets by name (configs, which name paths, are not part of it)
    for name in ("f1", "f2"):
        (tmp_path / name).mkdir()
        shutil.copyfile(tmp_path / "x.safetensors", tmp_path / name / "model.safetensors")
        shutil.copyfile(tmp_path / "a.hdf5", tmp_path / name / "task_demo.hdf5")
    (tmp_path / "f2" / "config.json").write_text('{"dir": "/elsewhere"}')
    assert content_digest(tmp_path / "f1") == content_digest(tmp_path / "f2")
    shutil.copyfile(tmp_path / "c.hdf5", tmp_path / "f2" / "task_demo.hdf5")
    assert content_digest(tmp_path / "f1") != content_digest(tmp_path / "f2")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="empty folder"):
        content_digest(tmp_path / "empty")


def test_digests_of_object_attributes_and_other_files_are_stable(tmp_path):
    # vlen strings and lists of strings read back as object arrays, whose raw bytes are pointers
    for name in ("a", "b"):
        with h5py.File(tmp_path / f"{name}.hdf5", "w") as f:
            f.attrs["tasks"] = ["open the drawer", "close it"]
            f.attrs["nothing"] = h5py.Empty("f")
            f.create_dataset("texts", data=["pick", "place"], dtype=h5py.string_dtype())
    assert content_digest(tmp_path / "a.hdf5") == content_digest(tmp_path / "b.hdf5")
    with h5py.File(tmp_path / "b.hdf5", "a") as f:
        f["texts"][1] = "push"
    assert content_digest(tmp_path / "a.hdf5") != content_digest(tmp_path / "b.hdf5")

    # a folder without HDF5 / safetensors files (a LeRobot dataset): every file under it, by relative path
    for name in ("l1", "l2"):
        (tmp_path / name / "data" / "chunk-000").mkdir(parents=True)
        (tmp_path / name / "meta").mkdir()
        (tmp_path / name / "data" / "chunk-000" / "file-000.parquet").write_bytes(b"PAR1 rows")
        (tmp_path / name / "meta" / "info.json").write_text('{"fps": 10}')
    assert content_digest(tmp_path / "l1") == content_digest(tmp_path / "l2")
    (tmp_path / "l2" / "meta" / "info.json").write_text('{"fps": 20}')
    assert content_digest(tmp_path / "l1") != content_digest(tmp_path / "l2")


def test_timing_sessions_merge_once_by_id(tmp_path):
    from robomutual.experiments.timing import merge_timing

    source, target = tmp_path / "a.json", tmp_path / "b.json"
    old = {"cells": 3, "seconds": 10.0}  # a session recorded before sessions had ids
    target.write_text(json.dumps({"sessions": [old, {"id": "s2", "seconds": 5.0}]}))
    source.write_text(json.dumps({"sessions": [old, {"id": "s2", "seconds": 9.0}, {"id": "s3", "seconds": 1.0}]}))
    merge_timing(source, target)
    assert json.loads(target.read_text())["sessions"] == [old, {"id": "s2", "seconds": 9.0},
                                                          {"id": "s3", "seconds": 1.0}]


def test_archive_then_resume_on_a_fresh_machine(tmp_path, capsys, monkeypatch):
    grid = tmp_path / "tiny.toml"
    grid.write_text(TINY_GRID.format(data=tmp_path / "data"))
    first, archive = tmp_path / "grid", tmp_path / "results"
    run = ["experiment", str(grid), "--progress=false", "--threads=1"]
    assert main([*run, f"--output_dir={first}", "--only=ambiguous/robomutual/train-visual/eval-text/*"]) == 0
    capsys.readouterr()
    (archive / "grid_source").mkdir(parents=True)  # an earlier archive's grid file, none of whose cells stay
    (archive / "grid_source" / "stale.toml").write_text('name = "stale"\n')
    assert main(["archive", str(first), f"--to={archive}"]) == 0
    assert not (archive / "grid_source" / "stale.toml").exists()
    # each of the 2 policies has 1 of its 2 cells (eval-text, not eval-visual) archived: said, as elsewhere it
    # would have to be retrained bit for bit
    assert "2 policies have only some of their cells archived" in capsys.readouterr().out
    archived = _results(archive)
    assert len(archived) == 2 and archived == _results(first)
    kept = {p.relative_to(archive).as_posix() for p in archive.rglob("*") if p.is_file()}
    assert not [k for k in kept if k.endswith((".hdf5", ".pt")) or "checkpoints" in k]  # no data, no policies
    # the stages downstream of the data travel (pretraining does not reproduce across CPU models)
    assert {k for k in kept if k.endswith(".safetensors")} == {
        "shared/encoders/broad/encoder/model.safetensors", "shared/encoders/broad/gap_stats_corpus.safetensors",
        "shared/ambiguous/embeddings_broad.safetensors"}
    assert not [k for k in kept if k.startswith("shared/") and k.split("/")[-1] in ("data.done.json", "corpus.done.json")]
    assert {"grid_source/tiny.toml", "timing.json", "report.md", "main.png"} <= kept
    assert "2 of 8 cells finished" in (archive / "report.md").read_text()
    inputs = json.loads(next(iter(archived.values())))["inputs"]
    assert set(inputs) == {"demos", "prompt_demos", "encoder", "embeddings", "gap_stats", "policy"}

    # a fresh machine: nothing but the archive. Its cells come in; their siblings (eval-visual) need the policies
    # retrained here, which must reproduce the archived cells' policies to be evaluated at all
    shutil.rmtree(tmp_path / "data")
    second = tmp_path / "grid2"
    capsys.readouterr()
    from robomutual.experiments import runner as runner_module

    def pretrain_again(cfg):
        raise AssertionError("the encoder was pretrained again instead of installed from the archive")

    from robomutual import runtime

    archived_cpu = runtime.cpu_model()
    with monkeypatch.context() as patch:  # as on another CPU: the archive's encoder is used, not a new one
        patch.setattr(runner_module, "pretrain", pretrain_again)
        patch.setattr(runtime, "cpu_model", lambda: "Another CPU @ 1.00GHz")
        assert main([*run, f"--output_dir={second}", f"--import_results={archive}",
                     "--only=ambiguous/robomutual/*"]) == 0
    log = capsys.readouterr().out
    assert "imported 2 finished cells" in log and "4 cells: 2 finished, 2 to run" in log
    assert f"cpu: {archived_cpu} archived, Another CPU @ 1.00GHz here" in log  # said, not refused
    assert "installed the archive's shared stages: ambiguous/embeddings_broad.done.json" in log
    assert content_digest(second / "shared" / "encoders" / "broad" / "encoder") == inputs["encoder"]
    resumed = _results(second)
    assert len(resumed) == 4 and all(resumed[k] == v for k, v in archived.items())
    for seed in (0, 1):
        cells = second / "cells" / "ambiguous" / "robomutual" / "train-visual"
        text, visual = (json.loads((cells / f"eval-{e}" / f"seed-{seed}" / "result.json").read_text())
                        for e in ("text", "visual"))
        assert visual["inputs"] == text["inputs"]  # the same data, encoder, statistics and policy
    sessions = json.loads((second / "timing.json").read_text())["sessions"]
    assert len(sessions) == 2  # the archived grid's session and this one

    # --import_only: the archive comes in, and no cell runs (the 6 cells it lacks stay to run, no policy is trained)
    only_import = tmp_path / "grid_import_only"
    capsys.readouterr()
    assert main([*run, f"--output_dir={only_import}", f"--import_results={archive}", "--import_only"]) == 0
    log = capsys.readouterr().out
    assert "--import_only: 2 of 8 cells finished, 6 left to run in 6 training groups" in log
    assert "ambiguous/robomutual/train-visual/seed-0" in log.split("training groups")[-1]
    assert _results(only_import) == archived
    assert not list((only_import / "cells").rglob("train.done.json"))
    sessions = json.loads((only_import / "timing.json").read_text())["sessions"]
    assert len(sessions) == 2 and sessions[-1]["cells_finished"] == 0
    # cells the archive does not hold: imported nothing, ran nothing, and no report of nothing (not an error)
    none_archived = tmp_path / "grid_import_none"
    assert main([*run, f"--output_dir={none_archived}", f"--import_results={archive}", "--import_only",
                 "--only=ambiguous/narrow/*"]) == 0
    assert "0 of 2 cells finished" in capsys.readouterr().out and not _results(none_archived)
    assert main([*run, f"--output_dir={tmp_path / 'no_archive'}", "--import_only"]) == 1
    assert "needs --import_results" in capsys.readouterr().err and not (tmp_path / "no_archive").exists()

    # a grid folder that computed other shared stages (here: other gap statistics) is refused the archive whole,
    # naming the stage; so is an archive whose policy is not the one trained here
    third = tmp_path / "grid3"
    shutil.copytree(second / "shared", third / "shared")
    stats = third / "shared" / "encoders" / "broad" / "gap_stats_corpus.safetensors"
    tensors = load_file(str(stats))
    first_key = sorted(tensors)[0]
    tensors[first_key] = tensors[first_key] + 1e-3
    with safe_open(str(stats), "pt") as f:
        metadata = f.metadata()
    save_file(tensors, str(stats), metadata=metadata)
    capsys.readouterr()
    assert main([*run, f"--output_dir={third}", f"--import_results={archive}"]) == 1
    err = capsys.readouterr().err
    assert "gap_stats" in err and "nothing was imported" in err and "encoder " not in err
    assert not (third / "cells").exists() or not _results(third)

    tampered = tmp_path / "tampered"
    shutil.copytree(archive, tampered)
    path = tampered / "cells" / "ambiguous" / "robomutual" / "train-visual" / "eval-text" / "seed-1" / "result.json"
    result = json.loads(path.read_text())
    result["inputs"]["policy"] = "e" * 64
    path.write_text(json.dumps(result))
    (second / "cells" / "ambiguous" / "robomutual" / "train-visual" / "eval-text" / "seed-1" / "result.json").unlink()
    capsys.readouterr()
    assert main([*run, f"--output_dir={second}", f"--import_results={tampered}", "--only=ambiguous/robomutual/*"]) == 1
    err = capsys.readouterr().err
    assert "policy eeeeeeeeeeee archived" in err and "trained here" in err

    # a cell whose episodes are missing is refused before anything is copied
    (archive / "cells" / "ambiguous" / "robomutual" / "train-visual" / "eval-text" / "seed-1" / "eval"
     / "eval_info.json").unlink()
    assert main([*run, f"--output_dir={second}", f"--import_results={archive}", "--only=ambiguous/robomutual/*"]) == 1
    assert "is incomplete" in capsys.readouterr().err
    assert not (second / "cells" / "ambiguous" / "robomutual" / "train-visual" / "eval-text" / "seed-1"
                / "result.json").exists()

    # a policy retrained here that differs from the one its finished siblings were evaluated with is refused
    sibling = second / "cells" / "ambiguous" / "robomutual" / "train-visual" / "eval-text" / "seed-0" / "result.json"
    result = json.loads(sibling.read_text())
    result["inputs"]["policy"] = "f" * 64
    sibling.write_text(json.dumps(result))
    (second / "cells" / "ambiguous" / "robomutual" / "train-visual" / "eval-visual" / "seed-0" / "result.json").unlink()
    assert main([*run, f"--output_dir={second}", "--only=ambiguous/robomutual/*"]) == 1
    assert "does not reproduce the imported cells'" in capsys.readouterr().err


def test_carried_stages_are_every_finished_stage_downstream_of_the_data(tmp_path, monkeypatch):
    from robomutual.experiments.archive import carried_stages, install_carried_stages

    shared = tmp_path / "archive" / "shared"
    files = {"corpus.done.json": "{}", "ambiguous/data.done.json": "{}", "ambiguous/generation_demos.json": "{}",
             "encoders/broad/done.json": "{}", "encoders/broad/config.json": "{}",
             "encoders/broad/encoder/config.json": "{}", "encoders/broad/checkpoints/000100/optimizer.pt": "",
             "ambiguous/embeddings_broad.done.json": "{}", "encoders/broad/gap_stats_corpus.done.json": "{}",
             "encoders/narrow/config.json": "{}"}  # narrow: pretraining, unfinished
    for name, text in files.items():
        (shared / name).parent.mkdir(parents=True, exist_ok=True)
        (shared / name).write_text(text)
    for name, value in (("encoders/broad/encoder/model.safetensors", 0.0),
                        ("ambiguous/embeddings_broad.safetensors", 1.0),
                        ("encoders/broad/gap_stats_corpus.safetensors", 2.0)):
        save_file({"w": torch.full((3,), value)}, str(shared / name))
    stages = carried_stages(shared)
    assert stages == {
        "ambiguous/embeddings_broad.done.json": ["ambiguous/embeddings_broad.safetensors"],
        "encoders/broad/done.json": ["encoders/broad/config.json", "encoders/broad/encoder/config.json",
                                     "encoders/broad/encoder/model.safetensors"],
        "encoders/broad/gap_stats_corpus.done.json": ["encoders/broad/gap_stats_corpus.safetensors"]}

    # a grid folder that finished the embeddings with other values is refused, and nothing is installed
    here = tmp_path / "grid" / "shared"
    (here / "ambiguous").mkdir(parents=True)
    save_file({"w": torch.full((3,), 9.0)}, str(here / "ambiguous/embeddings_broad.safetensors"))
    (here / "ambiguous/embeddings_broad.done.json").write_text("{}")
    with pytest.raises(InputError, match=r"ambiguous/embeddings_broad\.done\.json: ambiguous/embeddings_broad"):
        install_carried_stages(tmp_path / "archive" / "shared", here)
    assert not (here / "encoders").exists()
    # with the same values it installs what the folder lacks, markers included, and leaves the data to it
    save_file({"w": torch.full((3,), 1.0)}, str(here / "ambiguous/embeddings_broad.safetensors"))
    assert install_carried_stages(tmp_path / "archive" / "shared", here) == ["encoders/broad/done.json",
                                                                  "encoders/broad/gap_stats_corpus.done.json"]
    assert content_digest(here / "encoders/broad/encoder") == content_digest(shared / "encoders/broad/encoder")
    assert not (here / "ambiguous/data.done.json").exists() and not (here / "encoders/broad/checkpoints").exists()
    # the copy's order: every file before any marker, the encoder's marker before the markers computed from it
    import robomutual.experiments.archive as archive_module

    copied = []
    real_copy = shutil.copyfile
    monkeypatch.setattr(archive_module.shutil, "copyfile",
                        lambda a, b: (copied.append(Path(a).relative_to(shared).as_posix()), real_copy(a, b))[1])
    install_carried_stages(tmp_path / "archive" / "shared", tmp_path / "fresh" / "shared")
    markers = [i for i, name in enumerate(copied) if name.endswith("done.json")]
    assert len(copied) == 8 and min(markers) == len(copied) - 3
    assert copied[min(markers)] == "encoders/broad/done.json"
    monkeypatch.undo()
    (shared / "encoders/broad/gap_stats_corpus.safetensors").unlink()
    with pytest.raises(InputError, match="finished but its files are missing"):
        carried_stages(shared)


def test_export_refuses_to_mix_pipelines_in_one_archive(tmp_path):
    from robomutual.experiments.archive import export_archive

    def cell(root, cell_id, encoder):
        folder = root / "cells" / cell_id
        (folder / "eval").mkdir(parents=True)
        (folder / "eval" / "eval_info.json").write_text("{}")
        inputs = {"demos": "d", "prompt_demos": "p", "encoder": encoder, "embeddings": "e", "gap_stats": "g"}
        (folder / "result.json").write_text(json.dumps({"inputs": inputs}))

    for root in (tmp_path / "grid", tmp_path / "results"):
        (root / "grid_source").mkdir(parents=True)
        (root / "grid_source" / "g.toml").write_text('name = "g"\n')
    cell(tmp_path / "grid", "ambiguous/robomutual/train-visual/eval-text/seed-1", "new")
    cell(tmp_path / "results", "ambiguous/robomutual/train-visual/eval-text/seed-0", "old")
    with pytest.raises(InputError, match="encoder differ"):
        export_archive(tmp_path / "grid", tmp_path / "results")
    assert not (tmp_path / "results" / "cells" / "ambiguous" / "robomutual" / "train-visual" / "eval-text"
                / "seed-1").exists()


def test_an_archive_of_another_grid_is_refused(tmp_path, capsys):
    grid = tmp_path / "tiny.toml"
    grid.write_text(TINY_GRID.format(data=tmp_path / "data"))
    archive = tmp_path / "results"
    (archive / "grid_source").mkdir(parents=True)
    (archive / "grid_source" / "tiny.toml").write_text(TINY_GRID.format(data=tmp_path / "data").replace(
        "steps = 2\n", "steps = 3\n"))
    assert main(["experiment", str(grid), f"--output_dir={tmp_path / 'grid'}", f"--import_results={archive}"]) == 1
    assert "another version of the grid" in capsys.readouterr().err


def test_stages_kept_apart_from_the_cells_import_with_import_stages(tmp_path, capsys, monkeypatch):
    """An archive as git keeps it (text only: results/*/shared/ is ignored) plus its `shared/` folder elsewhere:
    --import_stages installs that folder's encoder instead of pretraining one; without it the import says that
    the stages are computed here; a folder with no finished stage is refused."""
    grid = tmp_path / "tiny.toml"
    grid.write_text(TINY_GRID.format(data=tmp_path / "data"))
    first, archive, elsewhere = tmp_path / "grid", tmp_path / "results", tmp_path / "stages"
    run = ["experiment", str(grid), "--progress=false", "--threads=1"]
    assert main([*run, f"--output_dir={first}", "--only=ambiguous/robomutual/train-visual/eval-text/seed-0"]) == 0
    assert main(["archive", str(first), f"--to={archive}"]) == 0
    shutil.move(archive / "shared", elsewhere)  # what a clone of the repository holds: the text alone
    assert (archive / "report.md").is_file() and not (archive / "shared").exists()

    from robomutual.experiments import runner as runner_module

    def pretrain_again(cfg):
        raise AssertionError("the encoder was pretrained again instead of installed from --import_stages")

    capsys.readouterr()
    with monkeypatch.context() as patch:
        patch.setattr(runner_module, "pretrain", pretrain_again)
        assert main([*run, f"--output_dir={tmp_path / 'g2'}", f"--import_results={archive}",
                     f"--import_stages={elsewhere}", "--import_only"]) == 0
    log = capsys.readouterr().out
    assert "imported 1 finished cells" in log and "installed the archive's shared stages" in log
    assert content_digest(tmp_path / "g2" / "shared" / "encoders" / "broad" / "encoder") == \
        content_digest(first / "shared" / "encoders" / "broad" / "encoder")

    # without the stages: said before anything is computed (here the same CPU pretrains the same encoder)
    assert main([*run, f"--output_dir={tmp_path / 'g3'}", f"--import_results={archive}", "--import_only"]) == 0
    log = capsys.readouterr().out
    assert "carries no shared stages" in log and "--import_stages" in log

    (tmp_path / "empty").mkdir()
    assert main([*run, f"--output_dir={tmp_path / 'g4'}", f"--import_results={archive}",
                 f"--import_stages={tmp_path / 'empty'}", "--import_only"]) == 1
    assert "holds no finished shared stage" in capsys.readouterr().err
    assert main([*run, f"--output_dir={tmp_path / 'g5'}", f"--import_stages={elsewhere}"]) == 1
    assert "needs --import_results" in capsys.readouterr().err


def test_a_grid_imports_the_common_cells_and_policies_of_another_grids_folder(tmp_path, capsys, monkeypatch):
    """Another grid (its own name and cells, the same settings) imports from a grid folder of the first the cells
    both name, the shared stages and the trained policy, so that policy's cells the first lacks are evaluated with
    it: nothing is pretrained or trained here, and the new cells record the imported policy's digest. A grid of
    other settings is refused, and so is a source policy that is not the one its cells were evaluated with."""
    from robomutual.experiments import runner as runner_module

    data = tmp_path / "data"
    tiny = tmp_path / "tiny.toml"
    tiny.write_text(TINY_GRID.format(data=data))
    first = tmp_path / "grid"
    run = ["--progress=false", "--threads=1"]
    assert main(["experiment", str(tiny), *run, f"--output_dir={first}",
                 "--only=ambiguous/robomutual/train-visual/eval-text/seed-0"]) == 0
    settings = TINY_GRID.format(data=data).split("[[cells]]")[0]
    other = tmp_path / "other.toml"  # seed 0 only; the first grid's eval-text cell, and two it does not have
    other.write_text(settings.replace('name = "tiny"', 'name = "other"').replace("seeds = [0, 1]", "seeds = [0]")
                     + '[[cells]]\ntrain = "visual"\neval = ["text", "visual", "blind"]\nmethod = "robomutual"\n')

    def not_here(cfg):
        raise AssertionError("computed here instead of imported from the other grid's folder")

    second = tmp_path / "other_grid"
    capsys.readouterr()
    with monkeypatch.context() as patch:
        patch.setattr(runner_module, "pretrain", not_here)
        patch.setattr(runner_module, "train", not_here)
        assert main(["experiment", str(other), *run, f"--output_dir={second}", f"--import_results={first}",
                     "--import_only"]) == 0
        log = capsys.readouterr().out
        assert "holds results of another grid (tiny.toml) with this grid's settings" in log
        assert "imported 1 trained policies" in log and "imported 1 finished cells" in log
        cells = "cells/ambiguous/robomutual/train-visual"
        kept = second / cells / "seed-0/train/checkpoints/last"
        meta = json.loads((kept / "config.json").read_text())  # this folder's stages, not the source's
        assert meta["encoder_dir"] == str(second / "shared/encoders/broad/encoder") and \
            meta["embeddings"] == str(second / "shared/ambiguous/embeddings_broad.safetensors")
        # the source gone: the policy's other cells are evaluated from what this folder holds
        shutil.move(first, tmp_path / "moved")
        assert main(["experiment", str(other), *run, f"--output_dir={second}"]) == 0
    first = tmp_path / "moved"
    source = json.loads((first / cells / "eval-text/seed-0/result.json").read_text())
    assert (second / cells / "eval-text/seed-0/result.json").read_text() == \
        (first / cells / "eval-text/seed-0/result.json").read_text()
    for modality in ("visual", "blind"):  # evaluated here, with the imported policy and the installed stages
        result = json.loads((second / cells / f"eval-{modality}/seed-0/result.json").read_text())
        assert result["inputs"] == source["inputs"] and "other.toml" in result["command"]
    marker = json.loads((second / cells / "seed-0/train.done.json").read_text())
    assert marker["imported_from"] == str(tmp_path / "grid" / cells / "seed-0")
    assert marker["checkpoint"] == str(kept)
    assert content_digest(kept) == source["inputs"]["policy"]
    assert not list(second.rglob("*.tmp"))
    sessions = json.loads((second / "timing.json").read_text())["sessions"]
    assert len(sessions) == 2 and sessions[-1]["cells_finished"] == 2  # its own: the other grid's is not merged

    # a copy killed after its folder was whole but before its marker: the next import only writes the marker
    killed = tmp_path / "killed"
    shutil.copytree(second / cells / "seed-0/train", killed / cells / "seed-0/train", symlinks=True)
    assert main(["experiment", str(other), *run, f"--output_dir={killed}", f"--import_results={first}",
                 "--import_only"]) == 0
    assert "imported 1 trained policies" in capsys.readouterr().out
    assert json.loads((killed / cells / "seed-0/train.done.json").read_text())["checkpoint"] == \
        str(killed / cells / "seed-0/train/checkpoints/last")
    # and its config, copied from the second folder, now names the killed folder's stages
    assert json.loads((killed / cells / "seed-0/train/checkpoints/last/config.json").read_text())["encoder_dir"] \
        == str(killed / "shared/encoders/broad/encoder")

    # a training begun here (its folder, no marker) resumes: the source's policy is not copied, as is said
    begun = tmp_path / "begun"
    (begun / cells / "seed-0/train").mkdir(parents=True)
    assert main(["experiment", str(other), *run, f"--output_dir={begun}", f"--import_results={first}",
                 "--import_only"]) == 0
    assert "policies of ambiguous/robomutual/train-visual/seed-0 are not copied" in capsys.readouterr().out
    assert not (begun / cells / "seed-0/train.done.json").exists()
    assert not any((begun / cells / "seed-0/train").iterdir())

    # other settings (the policy trains 3 steps, not 2): other experiments, refused before anything is copied
    longer = tmp_path / "longer.toml"
    longer.write_text(other.read_text().replace('name = "other"', 'name = "longer"').replace("steps = 2\n",
                                                                                         "steps = 3\n"))
    assert main(["experiment", str(longer), *run, f"--output_dir={tmp_path / 'g3'}", f"--import_results={first}",
                 "--import_only"]) == 1
    assert "are not those of" in capsys.readouterr().err and not (tmp_path / "g3" / "cells").exists()
    # a folder of this very grid that another grid of other settings also wrote into: refused all the same
    mixed = tmp_path / "mixed"
    shutil.copytree(first, mixed, symlinks=True)
    shutil.copyfile(longer, mixed / "grid_source" / "longer.toml")
    assert main(["experiment", str(tiny), *run, f"--output_dir={tmp_path / 'g5'}", f"--import_results={mixed}",
                 "--import_only"]) == 1
    assert "holds results of longer.toml" in capsys.readouterr().err and not (tmp_path / "g5" / "cells").exists()
    # and a grid of other settings is refused a folder another grid ran in (its cells of the same id differ)
    assert main(["experiment", str(longer), *run, f"--output_dir={first}"]) == 1
    assert "or a grid with other settings" in capsys.readouterr().err
    assert not (first / "grid_source" / "longer.toml").exists()

    # a source whose kept policy is not the one its cells were evaluated with: nothing is imported
    tampered = tmp_path / "tampered"
    shutil.copytree(first, tampered, symlinks=True)
    weights = tampered / cells / "seed-0/train/checkpoints/last/model.safetensors"
    tensors = load_file(str(weights))
    key = sorted(tensors)[0]
    tensors[key] = tensors[key] + 1.0
    with safe_open(str(weights), "pt") as f:
        metadata = f.metadata()
    save_file(tensors, str(weights), metadata=metadata)
    assert main(["experiment", str(other), *run, f"--output_dir={tmp_path / 'g4'}", f"--import_results={tampered}",
                 "--import_only"]) == 1
    err = capsys.readouterr().err
    assert "archived, " in err and str(tampered / cells / "seed-0/train/checkpoints/last") in err
    assert not (tmp_path / "g4" / "cells").exists() or not _results(tmp_path / "g4")

    # a source whose checkpoints/last is an absolute link: its copy would still be the source's files
    linked = tmp_path / "linked"
    shutil.copytree(first, linked, symlinks=True)
    last = linked / cells / "seed-0/train/checkpoints/last"
    step = last.resolve()
    last.unlink()
    last.symlink_to(step)
    assert main(["experiment", str(other), *run, f"--output_dir={tmp_path / 'g6'}", f"--import_results={linked}",
                 "--import_only"]) == 1
    assert "links out of its folder" in capsys.readouterr().err
    assert not (tmp_path / "g6" / cells / "seed-0/train").exists()
