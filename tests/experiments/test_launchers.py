"""`robomutual experiment --launcher=local|ray|slurm` on a tiny grid: 2 training groups (2 seeds) of 2 cells each.

SLURM is tested only by the job specs it would submit: there is no SLURM here, so fake `srun` and `sbatch`
record what submitit hands them, and nothing runs.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest
import yaml

from robomutual.cli import main
from robomutual.errors import InputError
from robomutual.experiments import runner as runner_module
from robomutual.experiments.config import ExperimentConfig
from robomutual.experiments.experiment import make_launcher
from robomutual.experiments.grid import load_grid, parse_grid
from robomutual.experiments.group_task import GridTaskError, GroupOutcome, Jobs, worker_info
from robomutual.experiments.group_task import lost_outcome as _lost
from robomutual.experiments.launchers import LocalLauncher, import_ray
from robomutual.experiments.layout import same_grid
from robomutual.experiments.plan import Stage
from robomutual.experiments.slurm_launcher import SlurmLauncher
from tests.experiments.conftest import TINY_GRID, finished_results

# a convnet policy a few kB large: checkpoints cost nothing, a training step a few milliseconds
FAST_POLICY = {
    "backbone": "convnet",
    "conv_widths": [8, 16],
    "feature_dim": 32,
    "film_hidden_mult": 1,
    "mlp_width": 32,
}
GROUPS = {"ambiguous/robomutual/train-visual/seed-0", "ambiguous/robomutual/train-visual/seed-1"}


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    """One data_root for the module: the demos are generated once (grids share data_root's datasets)."""
    return tmp_path_factory.mktemp("data")


def write_grid(folder: Path, data_root: Path, steps: int = 8, **tables) -> Path:
    """The tiny grid of test_runner with one block (robomutual, trained on visual goals, 2 eval modalities)."""
    data = tomllib.loads(TINY_GRID.format(data=data_root))
    data["name"] = "launch"
    data["policy"].update(FAST_POLICY, steps=steps)
    data["cells"] = [{"train": "visual", "eval": ["text", "visual"], "method": "robomutual"}]
    data.update(tables)
    path = folder / "launch.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _valid(results: dict[str, str]) -> dict[str, dict]:
    out = {}
    for path, text in results.items():
        result = json.loads(text)
        # 2 tasks x 1 episode
        assert result["success_any"]["n"] == 2 and 0 <= result["pc_success"] <= 100, path
        out[result["id"]] = result
    return out


def _weights(out: Path, training_id: str) -> dict:
    from safetensors.torch import load_file

    return load_file(out / "cells" / training_id / "train" / "checkpoints" / "last" / "model.safetensors")


def test_local_pool_computes_shared_stages_once_and_matches_one_worker(tmp_path, data_root, monkeypatch):
    grid = write_grid(tmp_path, data_root)
    out = tmp_path / "two_workers"
    computed: list[Path] = []  # the markers whose work ran in this (the calling) process
    real_once = runner_module.once

    def spy(marker, work):  # once takes the marker as str or Path
        return real_once(marker, lambda: (computed.append(Path(marker)), work())[1])

    monkeypatch.setattr(runner_module, "once", spy)
    at_dispatch: dict[Path, tuple[int, int]] = {}
    real_dispatch = LocalLauncher.dispatch

    def dispatch(self, groups, on_result):
        assert {g[0].training_id for g in groups} == GROUPS and all(len(g) == 2 for g in groups)
        for marker in (out / "shared").rglob("*.json"):
            at_dispatch[marker] = (marker.stat().st_ino, marker.stat().st_mtime_ns)
        return real_dispatch(self, groups, on_result)

    monkeypatch.setattr(LocalLauncher, "dispatch", dispatch)
    assert main(["experiment", str(grid), f"--output_dir={out}", "--workers=2", "--progress=false"]) == 0

    two = _valid(finished_results(out))
    assert len(two) == 4
    shared = [m for m in computed if out / "shared" in m.parents]
    assert shared and len(shared) == len(set(shared)), "a shared stage was computed twice"
    assert set(shared) == {m for m in at_dispatch if m.name.endswith("done.json")}  # all, before dispatching
    assert not [m for m in computed if out / "cells" in m.parents], "a cell ran in the calling process"
    # no worker wrote a shared marker: each is the file the calling process wrote before dispatching
    assert at_dispatch and {m: (m.stat().st_ino, m.stat().st_mtime_ns) for m in at_dispatch} == at_dispatch
    assert set((out / "shared").rglob("*.json")) == set(at_dispatch)
    pids = {json.loads((out / "cells" / g / "worker.json").read_text())["pid"] for g in GROUPS}
    assert os.getpid() not in pids
    session = json.loads((out / "timing.json").read_text())["sessions"][-1]
    assert session["launcher"] == "local" and session["workers"] == 2 and session["threads_per_worker"] == 1
    assert "4 of 4 cells finished" in (out / "report.md").read_text()

    # one worker (today's in-process run) on the same shared stages gives the same cells, results and policies
    monkeypatch.undo()
    one_dir = tmp_path / "one_worker"
    shutil.copytree(out / "shared", one_dir / "shared")
    assert main(["experiment", str(grid), f"--output_dir={one_dir}", "--progress=false", "--threads=1"]) == 0
    one = _valid(finished_results(one_dir))
    assert set(one) == set(two)
    keys = ("pc_success", "success_any", "success_last", "per_task", "command")
    assert {c: {k: r[k] for k in keys} for c, r in one.items()} == {
        c: {k: r[k] for k in keys} for c, r in two.items()
    }
    for group in GROUPS:
        a, b = _weights(out, group), _weights(one_dir, group)
        assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a), group
    session = json.loads((one_dir / "timing.json").read_text())["sessions"][-1]
    assert session["launcher"] == "local" and session["workers"] == 1


def test_ray_worker_killed_mid_training_resumes_its_policy(tmp_path, data_root, capsys):
    try:
        ray = import_ray()
    except InputError:
        pytest.skip("ray is not installed (pip install 'robomutual[cluster]')")
    # long enough a training that the kill lands between its first checkpoint and its end
    grid = write_grid(tmp_path, data_root, steps=240)
    out = tmp_path / "ray"
    victim = out / "cells" / "ambiguous/robomutual/train-visual/seed-0"
    killed: dict = {}

    def kill_after_first_checkpoint() -> None:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and not killed:
            if (victim / "worker.json").is_file() and (victim / "train" / "checkpoints" / "last").exists():
                killed["done_before"] = (victim / "train.done.json").exists()
                killed["step"] = (victim / "train" / "checkpoints" / "last").resolve().name
                killed["pid"] = json.loads((victim / "worker.json").read_text())["pid"]
                os.kill(killed["pid"], signal.SIGKILL)
            time.sleep(0.02)

    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=200 * 1024**2)
    try:
        watcher = threading.Thread(target=kill_after_first_checkpoint, daemon=True)
        watcher.start()
        # Ray re-runs a task whose worker died: the retry resumes the policy and the run completes
        first = main(["experiment", str(grid), f"--output_dir={out}", "--launcher=ray", "--progress=false"])
        watcher.join(timeout=1)
        assert killed.get("pid"), "the watched group's worker never wrote its first checkpoint"
        assert not killed["done_before"], "the kill landed after the training ended: make it longer"
        assert first == 0
        # a re-run finds every cell finished
        assert (
            main(["experiment", str(grid), f"--output_dir={out}", "--launcher=ray", "--progress=false"]) == 0
        )
    finally:
        ray.shutdown()
    assert "4 cells: 4 finished, 0 to run" in capsys.readouterr().out
    results = _valid(finished_results(out))
    assert len(results) == 4 and all(len(list((out / "cells" / c).glob("result.json"))) == 1 for c in results)
    # the killed group resumed from its last checkpoint (its last training run started with --resume)
    train_config = json.loads((victim / "train" / "config.json").read_text())["config"]
    assert train_config["resume"] == str(victim / "train"), "the killed policy was trained again from nothing"
    assert json.loads((victim / "worker.json").read_text())["pid"] != killed["pid"]
    assert int(killed["step"]) < 240 and json.loads((victim / "train.done.json").read_text())
    sessions = json.loads((out / "timing.json").read_text())["sessions"]
    assert {s["launcher"] for s in sessions} == {"ray"} and sessions[0]["workers"] == 2


FAKE_SLURM = """#!/bin/sh
# stands in for sbatch: keeps each submitted script, answers like sbatch
cp "$1" "{record}/$(date +%s%N).sh"
echo "Submitted batch job 4242"
"""


def test_slurm_submits_one_job_per_training_group_from_the_template(tmp_path, data_root, monkeypatch):
    # SLURM is tested only by its job specs: the sbatch script and the pickled task of each job
    pytest.importorskip("submitit", reason="submitit is not installed (pip install 'robomutual[cluster]')")
    from submitit.core.utils import DelayedSubmission

    bin_dir, record = tmp_path / "bin", tmp_path / "submitted"
    bin_dir.mkdir()
    record.mkdir()
    (bin_dir / "sbatch").write_text(FAKE_SLURM.format(record=record))
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 1\n")  # submitit looks for srun to know SLURM is here
    for tool in bin_dir.iterdir():
        tool.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    slurm = {
        "partition": "gpu-a100",
        "gpus_per_node": 1,
        "cpus_per_task": 4,
        "timeout_min": 90,
        "mem_gb": 16,
        "setup": ["source .venv/bin/activate"],
        "additional_parameters": {"account": "robots", "qos": "high"},
    }
    grid_file = write_grid(tmp_path, data_root, launcher={"num_cpus": 2, "slurm": slurm})
    root = tmp_path / "grid"
    (root / "grid_source").mkdir(parents=True)
    shutil.copyfile(grid_file, root / "grid_source" / grid_file.name)
    grid = load_grid(grid_file)
    launcher = make_launcher(ExperimentConfig(grid=str(grid_file), launcher="slurm"), grid, root)
    assert isinstance(launcher, SlurmLauncher)
    groups: dict[str, list] = {}
    for cell in grid.cells:
        groups.setdefault(cell.training_id, []).append(cell)

    jobs = launcher.submit(launcher.tasks(list(groups.values())))

    scripts = list(record.iterdir())
    assert len(scripts) == 1, "the groups go as one job array"
    text = scripts[0].read_text()
    for line in (
        "#SBATCH --partition=gpu-a100",
        "#SBATCH --gpus-per-node=1",
        "#SBATCH --cpus-per-task=4",
        "#SBATCH --time=90",
        "#SBATCH --mem=16GB",
        "#SBATCH --account=robots",
        "#SBATCH --qos=high",
        "#SBATCH --array=0-1%2",
        "#SBATCH --job-name=robomutual-launch",
        "source .venv/bin/activate",
    ):
        assert line in text, line
    assert f"{sys.executable} -u -m submitit.core._submit" in text
    assert [job.job_id for job in jobs] == ["4242_0", "4242_1"] and launcher.info()["workers"] == 2
    tasks = [DelayedSubmission.load(job.paths.submitted_pickle).args[0] for job in jobs]
    assert [t.cells for t in tasks] == [tuple(g) for g in groups.values()]  # one job per training group
    assert {t.threads for t in tasks} == {4} and {t.root for t in tasks} == {str(root)}
    assert tasks[0].grid_file == str(root / "grid_source" / grid_file.name) and tasks[0].source == str(
        grid_file
    )

    # a re-run while a group's job is still queued would train its policy twice at once: refused, naming it
    assert json.loads(launcher.jobs_file.read_text()) == dict(zip(groups, ["4242_0", "4242_1"], strict=True))
    queue = tmp_path / "queue.txt"
    (bin_dir / "squeue").write_text(f"#!/bin/sh\ncat {queue}\n")
    (bin_dir / "squeue").chmod(0o755)
    queue.write_text("4242_0 PENDING\n4242_1 COMPLETED\n999_0 RUNNING\n")
    seed0, seed1 = sorted(groups)
    again = make_launcher(ExperimentConfig(grid=str(grid_file), launcher="slurm"), grid, root)
    with pytest.raises(InputError, match=r"still queued or running"):  # before any shared stage is computed
        again.check_before_work([seed1, seed0])
    with pytest.raises(InputError, match=r"still queued or running") as info:
        again.submit(again.tasks(list(groups.values())))
    assert f"{seed0} (job 4242_0, PENDING)" in str(info.value) and seed1 not in str(info.value)
    assert "scancel 4242_0" in str(info.value) and len(list(record.iterdir())) == 1  # nothing submitted
    # a local re-run beside the queued job would train the same policy into the same folder: refused too
    pool = make_launcher(ExperimentConfig(grid=str(grid_file), launcher="local", workers=2), grid, root)
    with pytest.raises(InputError, match=r"--launcher=local.*scancel 4242_0"):
        pool.check_before_work([seed0])
    queue.write_text("4242_0 COMPLETED\n")  # ended: the re-run submits what is left
    again.submit(again.tasks([groups[seed0]]))
    assert len(list(record.iterdir())) == 2 and set(json.loads(launcher.jobs_file.read_text())) == set(groups)


def test_unknown_launchers_and_launcher_keys_are_refused_by_name(tmp_path, data_root, capsys, monkeypatch):
    grid = write_grid(tmp_path, data_root)
    assert main(["experiment", str(grid), f"--output_dir={tmp_path / 'out'}", "--launcher=kubernetes"]) == 1
    err = capsys.readouterr().err
    assert "kubernetes" in err and "local, ray, slurm" in err and not (tmp_path / "out").exists()
    assert main(["experiment", str(grid), "--launcher=ray", "--workers=2"]) == 1
    assert "--workers applies to --launcher=local" in capsys.readouterr().err
    data = tomllib.loads(TINY_GRID.format(data=data_root))
    with pytest.raises(InputError, match=r"\[launcher.slurm\].*'partion'"):
        parse_grid({**data, "launcher": {"slurm": {"partion": "gpu"}}})
    with pytest.raises(InputError, match=r"\[launcher\].*'num_cpu'"):
        parse_grid({**data, "launcher": {"num_cpu": 2}})
    with pytest.raises(InputError, match="num_gpus=-1"):
        parse_grid({**data, "launcher": {"num_gpus": -1}})
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(InputError, match=r"robomutual\[cluster\]"):
        import_ray()


def test_a_failing_group_fails_the_run_with_its_cell_id_and_traceback(tmp_path, data_root):
    grid = load_grid(write_grid(tmp_path, data_root))
    cfg = ExperimentConfig(grid=str(tmp_path / "gone.yaml"), workers=2)  # the workers find no grid file
    launcher = make_launcher(cfg, grid, tmp_path / "out")
    finished = []
    with pytest.raises(GridTaskError) as info:
        launcher.dispatch([[c for c in grid.cells if c.seed == 0]], finished.append)
    message = str(info.value)
    assert grid.cells[0].id in message and "Traceback (most recent call last)" in message
    assert "gone.yaml does not exist" in message and "local worker" in message and not finished
    # the worker recorded it where --status finds it
    record = json.loads((tmp_path / "out" / "cells" / grid.cells[0].training_id / "failed.json").read_text())
    assert record["cell"] == grid.cells[0].id and "gone.yaml does not exist" in record["error"]


def test_groups_cancelled_after_a_failure_are_reported_as_not_started_not_as_failed(tmp_path, data_root):
    grid = load_grid(write_grid(tmp_path, data_root))
    launcher = make_launcher(ExperimentConfig(grid=str(tmp_path / "gone.yaml"), workers=2), grid, tmp_path / "out")
    groups = [[c for c in grid.cells if c.seed == seed] for seed in (0, 1)]
    failed, cancelled = launcher.tasks(groups)

    def outcomes(tasks):  # what the pool yields when the first group fails and the second is cancelled
        yield GroupOutcome(failed.training_id, [c.id for c in failed.cells], failed=failed.cells[0].id,
                           error="Traceback: boom", worker=worker_info("local"))
        yield _lost(cancelled, "not started: another group failed first", not_started=True)

    launcher.run = outcomes
    with pytest.raises(GridTaskError) as info:
        launcher.dispatch(groups, lambda result: None)
    message = str(info.value)
    assert message.startswith("1 of 2 training groups failed") and "boom" in message
    assert (f"1 training group(s) did not start, as a group had failed (a re-run runs them): "
            f"{cancelled.training_id}") in message
    assert f"cell {cancelled.cells[0].id}" not in message


def test_a_group_counts_as_started_only_by_a_worker_record_written_after_dispatch(tmp_path, data_root):
    # the local pool fails every pending task once a worker dies: those whose worker never wrote its
    # worker.json in this session never started
    from robomutual.experiments.group_task import started_since as _started_since

    grid = load_grid(write_grid(tmp_path, data_root))
    launcher = make_launcher(ExperimentConfig(grid=str(tmp_path / "g.yaml"), workers=2), grid, tmp_path / "out")
    task = launcher.tasks([[c for c in grid.cells if c.seed == 0]])[0]
    record = tmp_path / "out" / "cells" / task.training_id / "worker.json"
    record.parent.mkdir(parents=True)
    record.write_text("{}")  # an earlier session's worker
    since = record.stat().st_mtime + 1.0
    assert not _started_since(task, since)
    os.utime(record, (since + 1, since + 1))  # this session's worker wrote it
    assert _started_since(task, since)
    record.unlink()
    assert not _started_since(task, 0.0)


def test_a_grid_changed_only_in_its_launcher_table_is_the_same_grid(tmp_path, data_root):
    (tmp_path / "a").mkdir()
    recorded = write_grid(tmp_path / "a", data_root)
    moved = write_grid(tmp_path, data_root, launcher={"num_cpus": 4, "slurm": {"partition": "gpu"}})
    changed = tmp_path / "c.yaml"
    changed.write_text(moved.read_text().replace("steps: 8", "steps: 9"))
    assert same_grid(recorded, recorded) and same_grid(recorded, moved)
    assert not same_grid(recorded, changed)
    # added cells (a blind control block) are the same grid, and so are more episodes (the cells are evaluated
    # again); fewer episodes are not
    (tmp_path / "e").mkdir()
    added = write_grid(tmp_path / "e", data_root, cells=[
        {"train": "visual", "eval": ["text", "visual"], "method": "robomutual"},
        {"train": "visual", "eval": "blind", "method": "robomutual"}])
    (tmp_path / "d").mkdir()
    other_episodes = write_grid(tmp_path / "d", data_root, cells=[
        {"train": "visual", "eval": ["text", "visual"], "method": "robomutual", "episodes": 3}])
    fewer = tmp_path / "f.yaml"
    fewer.write_text(other_episodes.read_text().replace("episodes: 3", "episodes: 1"))
    assert same_grid(recorded, added) and same_grid(recorded, other_episodes) and not same_grid(other_episodes, fewer)


# ---- the stage job ----------------------------------------------------------------------------------------------


def _stage_grid(tmp_path: Path, variant: str) -> Path:
    """The tiny grid (3 methods: the broad and the narrow encoder, synthetic captions), in three variants of
    where its data and encoder come from; the narrow encoder's corpus file is there (its check reads it)."""
    data = tomllib.loads(TINY_GRID.format(data=tmp_path / "data"))
    corpus = tmp_path / "data" / "corpus_mt50_policycam_32px"
    if variant == "given_encoder":  # encoder.steps = 0: nothing pretrained, no corpus needed
        data["encoder"].update(steps=0, narrow_overrides={"small_cnn_width": 16})
    elif variant == "users_data":
        corpus = tmp_path / "corpus"
        data["data"].update(datasets={"ambiguous": str(tmp_path / "demos")}, corpus=str(corpus))
    corpus.mkdir(parents=True)
    (corpus / "button-press_demo.hdf5").touch()
    path = tmp_path / "stages.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _recorded(root: Path, grid_file: Path) -> None:
    """The grid file as run_experiment records it in the grid folder (workers read that copy)."""
    (root / "grid_source").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(grid_file, root / "grid_source" / grid_file.name)


@pytest.mark.parametrize("variant", ["generated", "given_encoder", "users_data"])
def test_the_stage_job_computes_exactly_the_planned_stages_of_the_selected_cells(tmp_path, monkeypatch, variant):
    """run_stages computes each stage its cells need once and no other, and those are the plan's stages (which
    --status and the launchers' skipping of a done stage job read): a stage only a method outside the selection
    needs is not computed. Stages are stubbed: a marker is written instead of the work."""
    from robomutual.experiments.jobs import run_stages
    from robomutual.experiments.layout import write_json as _write_json
    from robomutual.experiments.plan import plan_grid

    grid_file = _stage_grid(tmp_path, variant)
    root = tmp_path / "out"
    _recorded(root, grid_file)
    grid = load_grid(grid_file)
    computed: list[Path] = []

    def stub_once(marker: str | Path, work) -> dict:  # once's contract, without the work
        marker = Path(marker)
        if not marker.is_file():
            computed.append(marker)
            _write_json(marker, {})
        return {}

    monkeypatch.setattr(runner_module, "once", stub_once)
    launcher = make_launcher(ExperimentConfig(grid=str(grid_file), workers=2), grid, root)
    broad = [c for c in grid.cells if c.method == "robomutual"]
    done = run_stages(launcher.stage_job(broad))
    planned = {root / s.marker for s in plan_grid(grid, broad).stages}
    assert computed and set(computed) == planned and len(computed) == len(planned)
    assert done["computed"] == [s.marker for s in plan_grid(grid, broad).stages]
    names = {m.relative_to(root).as_posix() for m in computed}
    assert not [n for n in names if "narrow" in n or "captioned" in n], names
    expected = {
        "generated": {"shared/ambiguous/data.done.json", "shared/corpus.done.json", "shared/encoders/broad/done.json",
                      "shared/ambiguous/embeddings_broad.done.json",
                      "shared/encoders/broad/gap_stats_corpus.done.json"},
        # no corpus: the given encoder's statistics come from the suite's embedding cache
        "given_encoder": {"shared/ambiguous/data.done.json", "shared/encoders/broad/done.json",
                          "shared/ambiguous/embeddings_broad.done.json",
                          "shared/ambiguous/gap_stats_broad.done.json"},
        # the user's demos and corpus: nothing generated
        "users_data": {"shared/encoders/broad/done.json", "shared/ambiguous/embeddings_broad.done.json",
                       "shared/encoders/broad/gap_stats_corpus.done.json"},
    }[variant]
    assert names == expected

    computed.clear()  # every cell: what the other methods add, and nothing computed twice
    run_stages(launcher.stage_job(grid.cells))
    every = {root / s.marker for s in plan_grid(grid, grid.cells).stages}
    assert set(computed) == every - planned and len(computed) == len(every - planned)
    assert {m.relative_to(root).as_posix() for m in computed} >= {
        "shared/encoders/narrow/done.json", "shared/ambiguous/embeddings_captioned.done.json"}


def test_the_stage_job_fails_when_a_planned_stage_was_not_computed(tmp_path, monkeypatch):
    # the groups would each compute it, at the same time: the stage job fails instead (SLURM: afterok never holds)
    from robomutual.errors import RobomutualError
    from robomutual.experiments.jobs import run_stages
    from robomutual.experiments.layout import write_json as _write_json

    grid_file = _stage_grid(tmp_path, "generated")
    root = tmp_path / "out"
    _recorded(root, grid_file)

    def once_missing_embeddings(marker: str | Path, work) -> dict:
        marker = Path(marker)
        if "embeddings" not in marker.name:
            _write_json(marker, {})
        return {}

    monkeypatch.setattr(runner_module, "once", once_missing_embeddings)
    grid = load_grid(grid_file)
    launcher = make_launcher(ExperimentConfig(grid=str(grid_file), workers=2), grid, root)
    with pytest.raises(RobomutualError, match=r"no marker: \['shared/ambiguous/embeddings_broad.done.json'\]"):
        run_stages(launcher.stage_job([c for c in grid.cells if c.method == "robomutual"]))


COUNTING_SBATCH = """#!/bin/sh
# stands in for sbatch: keeps each submitted script as <n>.sh and answers job 4242 + n
n=$(ls "{record}" | wc -l)
cp "$1" "{record}/$n.sh"
echo "Submitted batch job $((4242 + n))"
"""


def _fake_slurm(tmp_path: Path, monkeypatch) -> tuple[Path, Path]:
    """sbatch, srun and squeue stand-ins on PATH: the scripts submitted land in the returned record folder, squeue
    prints the returned queue file."""
    bin_dir, record, queue = tmp_path / "bin", tmp_path / "submitted", tmp_path / "queue.txt"
    bin_dir.mkdir()
    record.mkdir()
    queue.write_text("")
    (bin_dir / "sbatch").write_text(COUNTING_SBATCH.format(record=record))
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 1\n")  # submitit looks for srun to know SLURM is here
    (bin_dir / "squeue").write_text(f"#!/bin/sh\ncat {queue}\n")
    for tool in bin_dir.iterdir():
        tool.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    return record, queue


def _scripts(record: Path) -> list[str]:
    return [p.read_text() for p in sorted(record.iterdir(), key=lambda p: int(p.stem))]


def _groups(grid) -> list[list]:
    groups: dict[str, list] = {}
    for cell in grid.cells:
        groups.setdefault(cell.training_id, []).append(cell)
    return list(groups.values())


def test_slurm_submits_the_stage_job_first_and_the_group_jobs_after_it(tmp_path, data_root, monkeypatch):
    pytest.importorskip("submitit", reason="submitit is not installed (pip install 'robomutual[cluster]')")
    from submitit.core.utils import DelayedSubmission

    from robomutual.experiments.jobs import run_group, run_stages
    from robomutual.experiments.layout import write_json as _write_json
    from robomutual.experiments.runner import GridRunner
    from robomutual.experiments.slurm_jobs import STAGE_JOB, recorded_slurm_jobs

    record, queue = _fake_slurm(tmp_path, monkeypatch)
    slurm = {"partition": "gpu-a100", "gpus_per_node": 1, "cpus_per_task": 4, "timeout_min": 90,
             "setup": ["source .venv/bin/activate"], "additional_parameters": {"account": "robots"},
             "stages": {"timeout_min": 30, "mem_gb": 64, "additional_parameters": {"qos": "long"}}}
    grid_file = write_grid(tmp_path, data_root, launcher={"num_cpus": 2, "stage_cpus": 8, "stage_gpus": 1,
                                                          "slurm": slurm})
    root = tmp_path / "grid"
    _recorded(root, grid_file)
    grid = load_grid(grid_file)
    runner = GridRunner(grid, root)
    launcher = make_launcher(ExperimentConfig(grid=str(grid_file), launcher="slurm"), grid, root)
    launcher.prepare_stages(grid.cells, runner.missing_stages(grid.cells))
    jobs = launcher.submit(launcher.tasks(_groups(grid)))

    stage, array = _scripts(record)
    for line in ("#SBATCH --cpus-per-task=8", "#SBATCH --gpus-per-node=1", "#SBATCH --time=30", "#SBATCH --mem=64GB",
                 "#SBATCH --partition=gpu-a100", "#SBATCH --account=robots", "#SBATCH --qos=long",
                 "#SBATCH --job-name=robomutual-launch-stages", "source .venv/bin/activate"):
        assert line in stage, line
    assert "--array" not in stage and "--dependency" not in stage
    for line in ("#SBATCH --dependency=afterok:4242", "#SBATCH --kill-on-invalid-dep=yes", "#SBATCH --array=0-1%2",
                 "#SBATCH --cpus-per-task=4", "#SBATCH --time=90", "#SBATCH --account=robots",
                 "#SBATCH --job-name=robomutual-launch"):
        assert line in array, line
    assert "--qos" not in array and "--mem" not in array  # the stage job's changes stay its own
    staged = DelayedSubmission.load(launcher.submitted_stage_job.paths.submitted_pickle)
    assert staged.function is run_stages and staged.args[0].cells == tuple(grid.cells)
    assert staged.args[0].threads == 8  # the stage job's CPUs, not a group's 4
    assert {DelayedSubmission.load(j.paths.submitted_pickle).function for j in jobs} == {run_group}
    assert [j.job_id for j in jobs] == ["4243_0", "4243_1"] and launcher.info()["stage_job"] == "4242"
    seed0, seed1 = (g[0].training_id for g in _groups(grid))
    assert recorded_slurm_jobs(root / "slurm") == {STAGE_JOB: "4242", seed0: "4243_0", seed1: "4243_1"}

    # a re-run while the stage job still runs would compute its stages twice at once: refused, naming it
    queue.write_text("4242 RUNNING\n4243_0 PENDING\n")
    again = make_launcher(ExperimentConfig(grid=str(grid_file), launcher="slurm"), grid, root)
    with pytest.raises(InputError, match=r"shared stages \(job 4242, RUNNING\)") as info:
        again.check_before_work([seed1])
    assert "scancel 4242" in str(info.value) and seed1 not in str(info.value)

    # the stage job's failure is the run's error, naming it (SLURM cancels the groups that wait on it)
    class FailedJob:
        def result(self):
            raise RuntimeError("Traceback: boom in the stage job")

    launcher.submitted_stage_job = FailedJob()
    with pytest.raises(GridTaskError, match=r"shared-stage SLURM job 4242 failed(.|\n)*boom in the stage job"):
        launcher.wait_for_stages()

    # every stage done: no stage job, and the group jobs wait on nothing
    queue.write_text("")
    for s in runner.missing_stages(grid.cells):
        _write_json(root / s.marker, {})
    again = make_launcher(ExperimentConfig(grid=str(grid_file), launcher="slurm"), grid, root)
    again.prepare_stages(grid.cells, runner.missing_stages(grid.cells))
    again.submit(again.tasks(_groups(grid)))
    scripts = _scripts(record)
    assert len(scripts) == 3 and "--dependency" not in scripts[2] and again.stage_job_id is None


def test_detach_submits_and_returns_computing_nothing_on_the_submitting_machine(tmp_path, data_root, monkeypatch,
                                                                                 capsys):
    pytest.importorskip("submitit", reason="submitit is not installed (pip install 'robomutual[cluster]')")
    from robomutual.experiments.slurm_jobs import STAGE_JOB, recorded_slurm_jobs

    record, _ = _fake_slurm(tmp_path, monkeypatch)
    grid_file = write_grid(tmp_path, data_root)
    out = tmp_path / "grid"

    def no_stage_here(marker, work):
        raise AssertionError(f"{marker} was computed on the submitting machine")

    monkeypatch.setattr(runner_module, "once", no_stage_here)
    assert main(["experiment", str(grid_file), f"--output_dir={out}", "--launcher=slurm", "--detach",
                 "--progress=false"]) == 0
    stage, array = _scripts(record)
    assert "--dependency" not in stage and "#SBATCH --dependency=afterok:4242" in array
    assert recorded_slurm_jobs(out / "slurm") == {STAGE_JOB: "4242",
                                                  **{g: f"4243_{i}" for i, g in enumerate(sorted(GROUPS))}}
    assert not (out / "shared").exists() and not (out / "report.md").exists()
    printed = capsys.readouterr().out
    assert "--status" in printed and "the shared-stage job 4242, then 2 group jobs 4243_0, 4243_1" in printed
    session = json.loads((out / "timing.json").read_text())["sessions"][-1]
    assert session["detach"] and session["stage_job"] == "4242" and session["cells_finished"] == 0
    assert main(["experiment", str(grid_file), "--launcher=ray", "--detach"]) == 1
    assert "--detach applies to --launcher=slurm" in capsys.readouterr().err


class FakeRef:
    def __init__(self, value=None, error: BaseException | None = None) -> None:
        self.value, self.error = value, error


class FakeRemote:
    def __init__(self, ray: FakeRay, function, options: dict) -> None:
        self.ray, self.function, self.options_given = ray, function, options

    def options(self, **options) -> FakeRemote:
        return FakeRemote(self.ray, self.function, options)

    def remote(self, *args) -> FakeRef:
        """Run now, as Ray would once every ref argument is ready: a failed one fails this task unrun."""
        failed = next((a.error for a in args if isinstance(a, FakeRef) and a.error is not None), None)
        if failed is not None:
            ref = FakeRef(error=failed)
        else:
            try:
                ref = FakeRef(self.function(*(a.value if isinstance(a, FakeRef) else a for a in args)))
            except Exception as exc:
                ref = FakeRef(error=exc)
        self.ray.submitted.append({"function": self.function, "options": self.options_given, "args": args,
                                   "ref": ref})
        return ref


class FakeRay:
    """Ray's API as RayLauncher uses it; tasks run in this process, in the order they are submitted."""

    def __init__(self) -> None:
        self.inits: list[dict] = []
        self.submitted: list[dict] = []
        self.cancelled: list[FakeRef] = []
        self.initialized = False

    def is_initialized(self) -> bool:
        return self.initialized

    def init(self, **kwargs) -> None:
        self.inits.append(kwargs)
        self.initialized = True

    def shutdown(self) -> None:
        self.initialized = False

    def cluster_resources(self) -> dict:
        return {"CPU": 16.0, "GPU": 2.0}

    def remote(self, function) -> FakeRemote:
        return FakeRemote(self, function, {})

    def wait(self, refs: list, num_returns: int = 1) -> tuple[list, list]:
        return refs[:num_returns], refs[num_returns:]

    def get(self, ref: FakeRef):
        if ref.error is not None:
            raise ref.error
        return ref.value

    def cancel(self, ref: FakeRef) -> None:
        self.cancelled.append(ref)


RUNTIME_ENV = {"working_dir": ".", "pip": ["einops"], "env_vars": {"MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}}


def test_ray_runs_the_stage_task_first_the_groups_wait_on_it_and_runtime_env_reaches_ray_init(
        tmp_path, data_root, monkeypatch):
    ray = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", ray)
    ran: list[str] = []

    def stages(task):  # stand-ins for the stage job and a group's work: what ran, in which order
        ran.append("stages")
        return {"computed": ["shared/..."]}

    def group(task):
        ran.append(task.training_id)
        return GroupOutcome(task.training_id, [c.id for c in task.cells], worker=worker_info("ray"))

    def group_after(stage_result, task):  # as experiments.jobs.run_group_after: the group once the stages are done
        return group(task)

    grid_file = write_grid(tmp_path, data_root, launcher={"num_cpus": 2, "num_gpus": 0.5, "stage_cpus": 8,
                                                          "stage_gpus": 1, "ray": {"runtime_env": RUNTIME_ENV}})
    grid = load_grid(grid_file)
    launcher = make_launcher(ExperimentConfig(grid=str(grid_file), launcher="ray"), grid, tmp_path / "out",
                             Jobs(group=group, stages=stages, group_after=group_after))
    missing = [Stage("encoder broad", "shared/encoders/broad/done.json")]
    launcher.prepare_stages(grid.cells, missing)
    launcher.dispatch(_groups(grid), lambda result: None)

    assert ray.inits == [{"address": None, "runtime_env": RUNTIME_ENV}] and not ray.initialized
    first, *groups = ray.submitted
    assert first["function"] is stages and first["args"][0].cells == tuple(grid.cells)
    assert first["options"] == {"num_cpus": 8, "num_gpus": 1, "max_retries": 2, "name": "shared stages"}
    assert first["args"][0].threads == 8
    assert [g["function"] for g in groups] == [group_after] * 2
    assert all(g["args"][0] is first["ref"] for g in groups), "a group task does not wait on the stage task"
    assert {(g["options"]["num_cpus"], g["options"]["num_gpus"]) for g in groups} == {(2, 0.5)}
    assert ran == ["stages", *sorted(GROUPS)] and launcher.info()["stage_task"]

    # a failed stage task is the run's error; the groups waiting on it never run, and are cancelled
    ray.submitted.clear()
    ran.clear()

    def failing_stages(task):
        raise RuntimeError("boom in the stages")

    launcher.jobs = Jobs(group=group, stages=failing_stages, group_after=group_after)
    launcher.prepare_stages(grid.cells, missing)
    with pytest.raises(GridTaskError, match=r"shared stages failed on Ray, so no training group ran.*boom"):
        launcher.dispatch(_groups(grid), lambda result: None)
    assert ran == [] and ray.cancelled == [g["ref"] for g in ray.submitted[1:]] and not ray.initialized

    # every stage done: no stage task, and the group tasks wait on nothing
    ray.submitted.clear()
    launcher.prepare_stages(grid.cells, [])
    launcher.dispatch(_groups(grid), lambda result: None)
    assert [s["function"] for s in ray.submitted] == [group_after] * 2
    assert all(s["args"][0] is None for s in ray.submitted)

    # a runtime_env cannot reach a Ray this process already joined: refused, not dropped
    ray.initialized = True
    with pytest.raises(InputError, match=r"runtime_env=.*already initialized"):
        launcher.dispatch(_groups(grid), lambda result: None)


def test_a_group_that_does_not_see_the_stage_jobs_markers_fails_instead_of_computing_them(tmp_path, data_root,
                                                                                           monkeypatch):
    # e.g. a node without the shared filesystem: it would compute the stages itself, beside every other group
    from robomutual.experiments.jobs import run_group

    def no_stage_here(marker, work):
        raise AssertionError(f"a group computed {marker}")

    monkeypatch.setattr(runner_module, "once", no_stage_here)
    grid_file = write_grid(tmp_path, data_root)
    root = tmp_path / "out"
    _recorded(root, grid_file)
    grid = load_grid(grid_file)
    launcher = make_launcher(ExperimentConfig(grid=str(grid_file), workers=2), grid, root)
    task = launcher.tasks([[c for c in grid.cells if c.seed == 0]])[0]
    outcome = run_group(task)
    assert outcome.failed == task.cells[0].id and "AssertionError" not in outcome.error
    assert "are not done in" in outcome.error and "shared/encoders/broad/done.json" in outcome.error
    assert "filesystem every node mounts at the same path" in outcome.error
    assert json.loads(task.failure_record.read_text())["cell"] == task.cells[0].id
