"""Evaluation: Wilson intervals, held-out visual prompts, controls, and the loop on a real Meta-World env."""

from __future__ import annotations

import json

import numpy as np
import pytest

from robomutual.cli import main
from robomutual.envs.demos import make_jobs as make_demo_jobs
from robomutual.envs.demos import run_jobs
from robomutual.errors import InputError
from robomutual.eval.metrics import summarize, wilson_interval
from robomutual.eval.run import EvalConfig, evaluate, make_jobs
from robomutual.policy.train import TrainConfig, train
from robomutual.prompt_projection import ProjectionConfig
from tests.conftest import tiny_policy_config, write_square_episodes

TASKS = ["drawer-open", "drawer-close"]


@pytest.mark.parametrize(("k", "n", "low", "high"), [(0, 10, 0.0, 0.2775), (10, 10, 0.7225, 1.0),
                                                     (5, 10, 0.2366, 0.7634), (1, 20, 0.0089, 0.2361)])
def test_wilson_interval_known_values(k, n, low, high):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=1e-4) and hi == pytest.approx(high, abs=1e-4)
    s = summarize([True] * k + [False] * (n - k))
    assert s["pc_success"] == pytest.approx(100 * k / n) and s["ci95_low"] <= s["pc_success"] <= s["ci95_high"]


def test_wilson_interval_contains_the_estimate_at_every_count():
    # at 6 of 6 the float bound came out one ulp below 1, a negative error bar that crashed the success plot of
    # the ablations' 6-episodes-per-task cells
    for n in range(1, 121):
        for k in range(n + 1):
            low, high = wilson_interval(k, n)
            assert 0.0 <= low <= k / n <= high <= 1.0, (k, n, low, high)
    assert wilson_interval(6, 6)[1] == 1.0 and wilson_interval(0, 6)[0] == 0.0


@pytest.fixture(scope="module")
def prompt_dataset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("prompts")
    run_jobs(make_demo_jobs("ambiguous", folder, 3, 7, 32, None, 2.0, tasks=TASKS), 1, False)
    return folder


def test_visual_prompts_are_held_out_demos_of_the_task(prompt_dataset, tmp_path):
    import h5py

    policy = tmp_path / "policy"  # make_jobs reads only how the policy's data was read (none recorded: the defaults)
    policy.mkdir()
    (policy / "config.json").write_text("{}")

    demo_seeds = set()
    for name in TASKS:
        with h5py.File(prompt_dataset / f"{name}_demo.hdf5", "r") as f:
            demo_seeds |= {int(d.attrs["seed"]) for d in f["data"].values()}
    jobs = make_jobs(EvalConfig(policy=str(policy), tasks=TASKS, prompt="visual", prompt_dataset=str(prompt_dataset),
                                episodes=4))
    assert len(jobs) == 8
    for job in jobs:
        assert job.prompt.source_task == job.task and job.prompt.demo_path.startswith(str(prompt_dataset))
        assert job.prompt.demo_path.endswith(f"{job.task}_demo.hdf5")
        assert job.prompt.demo_seed != job.seed and job.seed not in demo_seeds
    wrong = make_jobs(EvalConfig(policy="-", tasks=TASKS, prompt="text", control="wrong", episodes=2))
    assert all(j.prompt.source_task != j.task and j.prompt.source_task in TASKS for j in wrong)
    blind = make_jobs(EvalConfig(policy="-", tasks=TASKS, control="blind", episodes=1))
    assert all(j.prompt.kind == "blind" for j in blind)
    para = make_jobs(EvalConfig(policy="-", tasks=TASKS, prompt="paraphrase", episodes=2))
    assert para[0].prompt.text != para[1].prompt.text


def test_raising_episodes_keeps_each_earlier_episodes_prompt(prompt_dataset, tmp_path):
    """Episode i of a task is prompted with the same demo at 3 episodes per task as at 12, and for a task evaluated
    alone as beside another: a cell whose episodes are raised re-runs its first episodes as they were."""
    policy = tmp_path / "policy"
    policy.mkdir()
    (policy / "config.json").write_text("{}")

    def prompts(episodes: int, tasks: list[str]) -> dict[tuple[str, int], str]:
        jobs = make_jobs(EvalConfig(policy=str(policy), tasks=tasks, prompt="visual",
                                    prompt_dataset=str(prompt_dataset), episodes=episodes))
        return {(j.task, j.episode): f"{j.prompt.demo_path}:{j.prompt.demo}" for j in jobs}

    few, many = prompts(3, TASKS), prompts(12, TASKS)
    assert all(many[key] == demo for key, demo in few.items())
    for task in TASKS:  # the draw still varies over a task's episodes
        assert len({demo for (t, _), demo in many.items() if t == task}) > 1
    alone = prompts(3, TASKS[1:])
    assert all(few[key] == demo for key, demo in alone.items())


def test_prompt_errors():
    with pytest.raises(InputError, match="--prompt_dataset"):
        make_jobs(EvalConfig(policy="-", tasks=TASKS, prompt="visual"))
    with pytest.raises(InputError, match="control='other'"):
        EvalConfig(control="other")
    with pytest.raises(InputError, match="prompt='audio'"):
        make_jobs(EvalConfig(policy="-", tasks=TASKS, prompt="audio"))


def test_eval_loop_on_meta_world(tiny_data, prompt_dataset, tmp_path):
    run = train(TrainConfig(dataset=str(tiny_data["episodes"]), embeddings=str(tiny_data["embeddings"]),
                            encoder_dir=str(tiny_data["encoder"]), policy=tiny_policy_config(), steps=1, batch_size=4,
                            output_dir=tmp_path / "train", progress=False, threads=1))
    out = tmp_path / "eval"
    assert main(["eval", f"--policy={run / 'checkpoints' / 'last'}", "--tasks=[drawer-open,drawer-close]",
                 "--prompt=visual", f"--prompt_dataset={prompt_dataset}", "--episodes=2", "--max_steps=3",
                 "--image_size=32", "--workers=1", f"--output_dir={out}", "--video_format=gif"]) == 0
    info = json.loads((out / "eval_info.json").read_text())
    assert len(info["per_episode"]) == 4
    episode = info["per_episode"][0]
    assert {"task", "seed", "success_any", "success_last", "steps", "prompt", "prompt_demo_seed"} <= set(episode)
    assert episode["steps"] == 3
    assert set(info["per_task"]) == set(TASKS)
    for stats in info["per_task"].values():
        assert set(stats) == {"success_any", "success_last"}
        assert {"n", "pc_success", "ci95_low", "ci95_high"} <= set(stats["success_any"])
    assert (out / "videos" / "drawer-open_ep0.gif").stat().st_size > 0
    assert (out / "success.png").stat().st_size > 2000


def test_paraphrase_prompts_are_held_out_only():
    from robomutual.envs.tasks import suite_tasks

    jobs = make_jobs(EvalConfig(policy="-", prompt="paraphrase", episodes=4))
    specs = {s.name: s for s in suite_tasks("ambiguous")}
    assert {j.task for j in jobs} == set(specs)
    for job in jobs:
        spec = specs[job.task]
        assert job.prompt.text in spec.eval_paraphrases and job.prompt.text not in spec.training_texts
    # every held-out paraphrase gets used across episodes (the prompt varies, it is not one fixed string)
    assert all({j.prompt.text for j in jobs if j.task == name} == set(s.eval_paraphrases) for name, s in specs.items())


def test_paraphrase_prompts_need_held_out_paraphrases():
    from robomutual.envs.tasks import TaskSpec
    from robomutual.eval.prompts import PromptBank

    with pytest.raises(InputError, match=r"\['bare'\] have no held-out paraphrases"):
        PromptBank([TaskSpec("bare", "s", "do it", paraphrases=())], "paraphrase")


def test_offline_eval_reports_losses_and_action_errors_per_goal_and_modality(tiny_data, tmp_path):
    """On held-out demos: every task, both modalities, own / sibling / null; own is the demos' own goal, so a
    policy fit on text goals (the tiny encoder's visual goals barely differ) does worse with its sibling's text."""
    from robomutual.eval.offline import GOALS, MODALITIES

    run = train(TrainConfig(dataset=str(tiny_data["episodes"]), embeddings=str(tiny_data["embeddings"]),
                            encoder_dir=str(tiny_data["encoder"]),
                            policy=tiny_policy_config(goal_dropout=0.2, dropout=0.0, backbone="convnet",
                                                      conv_widths=(8, 16), goal_proj_dim=32, goal_to_denoiser=True,
                                                      augment="none", train_modality="text"),
                            steps=300, batch_size=16, warmup_steps=5, lr=2e-3, output_dir=tmp_path / "train",
                            progress=False, threads=1))
    out = tmp_path / "offline"
    # held-out demos of the same tasks (another seed); the training demos themselves are refused
    write_square_episodes(tmp_path / "held_out", num_tasks=2, demos=3, length=8, size=32, seed=7)
    assert main(["eval", "--offline=true", f"--policy={run / 'checkpoints' / 'last'}",
                 f"--prompt_dataset={tmp_path / 'held_out'}", "--offline_frames=16", "--offline_early_frames=3",
                 f"--output_dir={out}"]) == 0
    with pytest.raises(InputError, match="6 of the 6 prompt demos are demos the policy trained on"):
        evaluate(EvalConfig(offline=True, policy=str(run / "checkpoints" / "last"),
                            prompt_dataset=str(tiny_data["episodes"]), offline_frames=16, output_dir=tmp_path / "y"))
    report = json.loads((out / "offline_eval.json").read_text())
    for part in ("all_steps", "early_steps"):
        for modality in MODALITIES:
            for goal in GOALS:
                cells = report[part][modality][goal]
                assert set(cells) == {"slide-left", "slide-right", "all"}
                assert all(c["loss"] > 0 and c["action_mae"] > 0 for c in cells.values())
    assert report["all_steps"]["siblings"] == {"slide-left": "slide-right", "slide-right": "slide-left"}
    text = report["all_steps"]["text"]
    assert text["own"]["all"]["loss"] < text["sibling"]["all"]["loss"]
    assert text["own"]["all"]["action_mae"] < text["sibling"]["all"]["action_mae"]
    assert "| text | slide-left |" in (out / "offline_eval.md").read_text()
    assert (out / "offline_eval.png").stat().st_size > 2000
    with pytest.raises(InputError, match="--offline=true needs"):
        evaluate(EvalConfig(offline=True, policy=str(run / "checkpoints" / "last"), output_dir=tmp_path / "x"))


@pytest.mark.parametrize("control, execution, videos, projection", [
    ("matched", "receding", 2, "none"), ("wrong", "receding", 2, "none"), ("matched", "ensemble", 0, "none"),
    ("matched", "receding", 2, "bank")])
def test_batched_eval_plays_the_per_worker_loops_episodes(tiny_data, tmp_path, control, execution, videos,
                                                          projection):
    """The same episodes, step for step: every recorded frame (which the actions move) equals the per-worker loop's,
    with 3 environments for 4 episodes (a slot takes the next job), the wrong control's probe, and, without videos
    (lazy rendering) and with temporal ensembling, the same results."""
    from robomutual.eval.batched import run_episodes_batched
    from robomutual.eval.rollout import WorkerSettings, run_episodes

    run = train(TrainConfig(dataset=str(tiny_data["episodes"]), embeddings=str(tiny_data["embeddings"]),
                            encoder_dir=str(tiny_data["encoder"]), policy=tiny_policy_config(), steps=2, batch_size=4,
                            output_dir=tmp_path / "train", progress=False, threads=1))
    cfg = EvalConfig(policy=str(run / "checkpoints" / "last"), tasks=TASKS, prompt="text", control=control,
                     episodes=2, videos_per_task=videos)
    jobs = make_jobs(cfg)
    settings = WorkerSettings(cfg.policy, None, 32, 8, False, None, execution,
                              projection=ProjectionConfig(projection))
    if projection != "none":  # both paths load the policy with its projector (the text prompts are projected)
        import torch

        from robomutual.eval import rollout

        threads = torch.get_num_threads()
        try:
            rollout._init(settings)
            assert rollout._state["policy"].projector is not None
        finally:  # what a worker keeps must not reach later tests of this process
            rollout._state.clear()
            torch.set_num_threads(threads)
    alone = run_episodes(jobs, settings, 1, progress=False)
    batched = run_episodes_batched(jobs, settings, 3, threads=1, progress=False)
    assert [(r.task, r.episode) for r in batched] == [(r.task, r.episode) for r in alone]
    for a, b in zip(alone, batched, strict=True):
        assert a.to_dict() == b.to_dict()
        if videos:
            assert len(a.frames) == len(b.frames) == 9
            assert all(np.array_equal(x, y) for x, y in zip(a.frames, b.frames, strict=True))
        else:
            assert a.frames is None and b.frames is None
    with pytest.raises(InputError, match="not --server"):
        EvalConfig(server="ws://x:1", batch_envs=4)
    with pytest.raises(InputError, match="start the server with it"):
        EvalConfig(server="ws://x:1", projection=ProjectionConfig("bank"))
    with pytest.raises(InputError, match="start the server with it"):
        EvalConfig(server="ws://x:1", bf16="true")
    with pytest.raises(InputError, match="unprojected and in fp32"):
        EvalConfig(offline=True, policy="p", prompt_dataset="d", projection=ProjectionConfig("bank"))
