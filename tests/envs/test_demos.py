"""Demo generation: the HDF5 layout key by key, determinism, resume, atomic writes, bad output folders."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from robomutual.cli import main
from robomutual.envs.demos import CORPUS_CAMERAS, make_jobs, run_jobs
from robomutual.envs.episode_file import is_complete
from robomutual.envs.tasks import get_task

TASKS = ["drawer-open", "drawer-close"]


def _jobs(out, **kw):
    args = dict(num_demos=2, seed=0, image_size=32, max_steps=150, max_attempts_factor=2.0, tasks=TASKS)
    args.update(kw)
    return make_jobs("ambiguous", out, **args)


def test_layout_key_by_key(tmp_path):
    results = run_jobs(_jobs(tmp_path), workers=1, show_progress=False)
    assert [r.demos for r in results] == [2, 2]
    with h5py.File(tmp_path / "drawer-open_demo.hdf5", "r") as f:
        data = f["data"]
        assert json.loads(data.attrs["problem_info"])["language_instruction"] == get_task("ambiguous", "drawer-open").instruction
        assert data.attrs["env_name"] == "drawer-open-v3" and bool(data.attrs["complete"])
        assert json.loads(data.attrs["env_args"])["image_size"] == 32
        assert int(data.attrs["num_demos"]) == 2 and sorted(data) == ["demo_0", "demo_1"]
        total = 0
        for name in data:
            demo = data[name]
            n = int(demo.attrs["num_samples"])
            total += n
            assert set(demo) == {"actions", "dones", "rewards", "states", "robot_states", "obs"}
            assert set(demo["obs"]) == {"agentview_rgb", "eye_in_hand_rgb", "ee_pos", "gripper_states", "joint_states"}
            assert demo["actions"].shape == (n, 4) and demo["actions"].dtype == np.float32
            assert demo["obs/agentview_rgb"].shape == (n, 32, 32, 3) and demo["obs/agentview_rgb"].dtype == np.uint8
            assert demo["obs/eye_in_hand_rgb"].shape == (n, 32, 32, 3)
            assert demo["robot_states"].shape == (n, 4) and demo["obs/joint_states"].shape == (n, 7)
            assert demo["dones"][-1] == 1 and demo["dones"][:-1].sum() == 0
            np.testing.assert_array_equal(demo.attrs["init_state"], demo["states"][0])
            np.testing.assert_array_equal(demo["obs/ee_pos"][:], demo["robot_states"][:, :3])
        assert int(data.attrs["total"]) == total


def test_seed_reproduces_across_worker_counts(tmp_path):
    run_jobs(_jobs(tmp_path / "a", tasks=TASKS[:1], num_demos=1), workers=1, show_progress=False)
    run_jobs(_jobs(tmp_path / "b", tasks=TASKS, num_demos=1), workers=2, show_progress=False)
    run_jobs(_jobs(tmp_path / "c", tasks=TASKS[:1], num_demos=1, seed=1), workers=1, show_progress=False)
    read = lambda d: h5py.File(d / "drawer-open_demo.hdf5", "r")["data/demo_0/actions"][:]  # noqa: E731
    np.testing.assert_array_equal(read(tmp_path / "a"), read(tmp_path / "b"))
    assert not np.array_equal(read(tmp_path / "a"), read(tmp_path / "c"))


def test_a_finished_file_of_another_seed_is_refused_not_reused(tmp_path):
    from robomutual.errors import InputError

    run_jobs(_jobs(tmp_path, tasks=TASKS[:1], num_demos=1), workers=1, show_progress=False)
    with pytest.raises(InputError, match=r"'seed': 0.*'seed': 1"):
        run_jobs(_jobs(tmp_path, tasks=TASKS[:1], num_demos=1, seed=1), workers=1, show_progress=False)
    run_jobs(_jobs(tmp_path, tasks=TASKS[:1], num_demos=1), workers=1, show_progress=False)  # the same seed resumes


def test_resume_skips_finished_tasks_and_redoes_partial_ones(tmp_path):
    jobs = _jobs(tmp_path, num_demos=1)
    run_jobs(jobs[:1], workers=1, show_progress=False)  # first task done
    finished = tmp_path / "drawer-open_demo.hdf5"
    mtime = finished.stat().st_mtime_ns
    partial = tmp_path / "drawer-close_demo.hdf5.partial"  # a killed run's leftover
    partial.write_bytes(b"half a file")
    results = run_jobs(jobs, workers=1, show_progress=False)
    assert [r.skipped for r in results] == [True, False]
    assert finished.stat().st_mtime_ns == mtime
    assert is_complete(tmp_path / "drawer-close_demo.hdf5", 1) and not partial.exists()


def test_interrupted_write_leaves_no_complete_looking_file(tmp_path, monkeypatch):
    import robomutual.envs.demos as demos_module

    calls = {"n": 0}
    real = demos_module.run_expert_episode

    def dies_on_second_episode(env, seed):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(env, seed)

    monkeypatch.setattr(demos_module, "run_expert_episode", dies_on_second_episode)
    with pytest.raises(KeyboardInterrupt):
        run_jobs(_jobs(tmp_path, tasks=TASKS[:1]), workers=1, show_progress=False)
    assert not (tmp_path / "drawer-open_demo.hdf5").exists()
    assert not list(tmp_path.glob("*.partial"))


def test_corpus_uses_other_cameras_and_paraphrases(tmp_path):
    results = run_jobs(make_jobs("mt10", tmp_path, 3, 0, 32, 200, 2.0, tasks=["drawer-close"], corpus=True),
                       workers=1, show_progress=False)
    assert results[0].demos == 3
    spec = get_task("mt10", "drawer-close")
    with h5py.File(tmp_path / "drawer-close_demo.hdf5", "r") as f:
        for demo in f["data"].values():
            assert demo.attrs["camera"] in CORPUS_CAMERAS
            assert demo.attrs["language_instruction"] in (spec.instruction, *spec.paraphrases)
            assert "eye_in_hand_rgb" not in demo["obs"]


def test_cli_rejects_unwritable_folder_and_unknown_task(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["demos", f"--out={blocker / 'sub'}", f"--output_dir={tmp_path / 'run'}"]) == 1
    assert "pass a writable --out" in capsys.readouterr().err
    assert main(["demos", "--tasks=[fly]", f"--out={tmp_path / 'd'}", f"--output_dir={tmp_path / 'run'}"]) == 1
    assert "unknown task 'fly'" in capsys.readouterr().err
    assert main(["demos", "--image_size=8", f"--out={tmp_path / 'd'}", f"--output_dir={tmp_path / 'run'}"]) == 1
    assert "image_size=8" in capsys.readouterr().err


def test_existing_files_are_never_silently_overwritten(tmp_path):
    run_jobs(_jobs(tmp_path, tasks=TASKS[:1], num_demos=2), workers=1, show_progress=False)
    path = tmp_path / "drawer-open_demo.hdf5"
    mtime = path.stat().st_mtime_ns
    fewer = run_jobs(_jobs(tmp_path, tasks=TASKS[:1], num_demos=1), workers=1, show_progress=False)
    assert fewer[0].skipped and fewer[0].demos == 2 and path.stat().st_mtime_ns == mtime  # a superset is kept
    with pytest.raises(ValueError, match="finished file with 2 demos, fewer than the 3 asked for"):
        run_jobs(_jobs(tmp_path, tasks=TASKS[:1], num_demos=3), workers=1, show_progress=False)
    assert path.stat().st_mtime_ns == mtime


def test_mt50_suite_demos_are_never_corpus_episodes(tmp_path, monkeypatch):
    """The corpus is MT50 with `seed`; the mt50 suite's own training demos must be other episodes."""
    import robomutual.envs.benchmark_data as bd
    from robomutual.envs.demos import episode_seed

    jobs = {}
    monkeypatch.setattr(bd, "generate", lambda js, workers, path: jobs.setdefault(path.stem, js) and {})
    for suite in ("mt50", "ambiguous"):
        bd.prepare(bd.BenchmarkData.at(tmp_path, suite, 32), suite, 3, 2, 3, 32, 0, 1, tmp_path / suite,
                   tasks=["drawer-open"], corpus_tasks=["drawer-open"])
        seeds = {name: {episode_seed(j.seed, j.spec.key, a) for j in js for a in range(3)}
                 for name, js in jobs.items()}
        assert not seeds["generation_demos"] & seeds["generation_corpus"], suite
        assert not seeds["generation_prompts"] & seeds["generation_corpus"], suite
        jobs.clear()


def test_prepare_suite_generates_only_the_suites_demos(tmp_path, monkeypatch):
    """A grid generates its corpus as a stage of its own: a suite's data stage must not generate it again."""
    import robomutual.envs.benchmark_data as bd

    jobs = {}
    monkeypatch.setattr(bd, "generate", lambda js, workers, path: jobs.setdefault(path.stem, js) and {})
    out = bd.prepare_suite(bd.BenchmarkData.at(tmp_path, "ambiguous", 32), "ambiguous", 3, 2, 32, 0, 1, tmp_path,
                           tasks=["drawer-open"])
    assert sorted(jobs) == ["generation_demos", "generation_prompts"] and sorted(out) == ["demos", "prompt_demos"]
