"""Rollouts of a policy on a built-in suite, in parallel worker processes (one torch thread each).

Each worker loads the policy once and keeps one environment per task. Episodes run to ``max_steps`` so that
both protocols can be read off one rollout: success at ANY step (LIBERO's official protocol) and success at
the LAST step (the Robo-MUTUAL code's); ``early_stop`` ends an episode at its first success (faster, and then
only the any-step protocol is reported).
"""

from __future__ import annotations

import multiprocessing as mp
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from robomutual.eval.prompts import PromptSpec, visual_prompt_frames


@dataclass(frozen=True)
class EpisodeJob:
    task: str
    suite: str
    episode: int
    seed: int
    prompt: PromptSpec
    control: str
    record_video: bool = False


@dataclass
class EpisodeResult:
    task: str
    episode: int
    seed: int
    control: str
    prompt_kind: str
    prompt: str
    prompt_task: str | None
    prompt_demo_seed: int | None
    success_any: bool
    success_last: bool | None
    first_success_step: int | None
    steps: int
    frames: list | None = None

    def to_dict(self) -> dict:
        out = asdict(self)
        out.pop("frames")
        return out


@dataclass(frozen=True)
class WorkerSettings:
    policy_path: str
    encoder_dir: str | None
    image_size: int
    max_steps: int | None
    early_stop: bool
    sampler: str | None
    execution: str
    threads: int = 1


_state: dict = {}


def _init(settings: WorkerSettings) -> None:
    import torch

    torch.set_num_threads(settings.threads)
    from robomutual.policy.inference import Policy

    _state["settings"] = settings
    _state["policy"] = Policy.from_pretrained(settings.policy_path, encoder_dir=settings.encoder_dir,
                                              sampler=settings.sampler, execution=settings.execution)
    _state["envs"] = {}


def _goal(policy, prompt: PromptSpec):
    from robomutual.policy.inference import TextPrompt, VisualPrompt

    if prompt.kind == "blind":
        return policy.blind_goal()
    if prompt.kind == "text":
        return TextPrompt(prompt.text)
    first, last = visual_prompt_frames(prompt)
    return VisualPrompt(first, last)


def run_episode(job: EpisodeJob) -> EpisodeResult:
    from robomutual.envs.factory import make_env

    settings: WorkerSettings = _state["settings"]
    policy = _state["policy"]
    envs = _state["envs"]
    if job.task not in envs:
        envs[job.task] = make_env(job.suite, job.task, settings.image_size, settings.max_steps)
    env = envs[job.task]
    policy.reset()
    goal = _goal(policy, job.prompt)
    # LIBERO: episode i starts from the task's i-th fixed initial state; Meta-World draws it from the seed
    obs, info = env.reset(seed=job.seed, options={"init_state": job.episode})
    frames = [obs["agentview"]] if job.record_video else None
    first_success, success = None, False
    steps = 0
    for steps in range(1, env.max_steps + 1):
        obs, _, terminated, truncated, info = env.step(policy.select_action(obs, goal))
        success = info["is_success"]
        if frames is not None:
            frames.append(obs["agentview"])
        if success and first_success is None:
            first_success = steps
            if settings.early_stop:
                break
        if terminated or truncated:
            break
    return EpisodeResult(job.task, job.episode, job.seed, job.control, job.prompt.kind, job.prompt.describe(),
                         job.prompt.source_task, job.prompt.demo_seed, first_success is not None,
                         None if settings.early_stop else bool(success), first_success, steps, frames)


def run_episodes(jobs: list[EpisodeJob], settings: WorkerSettings, workers: int, progress: bool = True
                 ) -> list[EpisodeResult]:
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc="eval", unit="episode", disable=not progress)
    results: list[EpisodeResult] = []
    if workers <= 1:
        _init(settings)
        try:
            for job in jobs:
                results.append(run_episode(job))
                bar.update(1)
        finally:
            for env in _state.get("envs", {}).values():
                env.close()
            _state.clear()
    else:
        ctx = mp.get_context("spawn")
        # group by task so a worker reuses its environments
        ordered = sorted(jobs, key=lambda j: (j.task, j.episode))
        with ctx.Pool(workers, initializer=_init, initargs=(settings,)) as pool:
            for result in pool.imap_unordered(run_episode, ordered, chunksize=1):
                results.append(result)
                bar.update(1)
    bar.close()
    return sorted(results, key=lambda r: (r.task, r.episode))


def write_video(frames: list[np.ndarray], path: Path, fps: int = 20) -> Path:
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    stack = np.stack(frames)
    if path.suffix == ".mp4":
        iio.imwrite(path, stack, plugin="pyav", codec="libx264", fps=fps)
    else:
        iio.imwrite(path, stack, duration=1000 / fps, loop=0)
    return path
