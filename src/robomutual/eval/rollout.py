"""Rollouts of a policy on a built-in suite, in parallel worker processes (one torch thread each).

Each worker loads the policy once and keeps one environment per task. Episodes run to ``max_steps`` so that
both protocols can be read off one rollout: success at ANY step (LIBERO's official protocol) and success at
the LAST step (the Robo-MUTUAL code's); ``early_stop`` ends an episode once its outcome is fixed (faster, and
then only the any-step protocol is reported).

The `wrong` control (task A prompted with its sibling B's prompt) is tracked on Meta-World: a probe follows B's
own success criterion on A's state (``prompt_task_success_any``: the policy did what the wrong prompt asked).
Where doing B passes through A's success (``TaskSpec.success_implied_by``: pick-place carries the puck through
reach's goal), the episode counts as a success only if A succeeded and B never did, so following the wrong
prompt can never score; early stop then ends such an episode at B's first success only, since a later B
success would still turn an A success into a failure. The revocation is one way on purpose: reach's success
does not imply pick-place's, and revoking pick-place episodes whenever the hand passed near the goal would let
a policy that ignores its prompt (and does pick-place) score 0 on the wrong control by accident. LIBERO has no probe, and tasks of different scenes (mt10, mt50) have nothing to probe: their wrong-control
episodes keep plain scoring and say so (``prompt_guard``).
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from robomutual.eval.prompts import PromptSpec, visual_prompt_frames
from robomutual.pools import finish_pool

if TYPE_CHECKING:  # the policy's modules load torch: imported where a worker loads a policy
    from robomutual.prompt_projection import ProjectionConfig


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
    success_any: bool  # the score: under the guarded wrong control, A succeeded and B never did
    success_last: bool | None
    first_success_step: int | None  # the episode task's first success, whether or not it counts
    steps: int
    task_success_any: bool  # the episode task's own success at some step, unguarded
    prompt_guard: bool = False  # whether the prompted task's success was tracked (wrong control, Meta-World)
    prompt_revokes: bool = False  # whether the prompted task's success revoked the episode task's (see above)
    prompt_task_success_any: bool | None = None  # the prompted task succeeded: the wrong prompt was followed
    prompt_task_first_success_step: int | None = None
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
    # ws://host:port of a `robomutual serve`: chunks come from it instead of a policy loaded here
    server: str | None = None
    server_token: str | None = None
    # where each worker's policy runs (resolved already: "cpu", "cuda", "cuda:1")
    device: str = "cpu"
    # how prompts of the modality the policy was not trained on reach it (policy.goal_bank.ProjectionConfig)
    projection: ProjectionConfig | None = None
    bf16: str = "auto"  # runtime.inference_bf16


_state: dict = {}


def _init(settings: WorkerSettings) -> None:
    import torch

    torch.set_num_threads(settings.threads)
    from robomutual.policy.inference import Policy

    _state["settings"] = settings
    if settings.server:
        from robomutual.serving.client import PolicyClient
        from robomutual.serving.remote import RemotePolicy

        # the same acting interface and chunk execution as Policy, with Policy's default seed (0)
        _state["policy"] = RemotePolicy(PolicyClient(settings.server, token=settings.server_token),
                                        execution=settings.execution)
        if mp.parent_process() is not None:  # a pool worker: close the connection when the worker exits
            from multiprocessing import util

            util.Finalize(None, _close_policy, exitpriority=10)
    else:
        _state["policy"] = Policy.from_pretrained(settings.policy_path, encoder_dir=settings.encoder_dir,
                                                  sampler=settings.sampler, execution=settings.execution,
                                                  device=settings.device, projection=settings.projection,
                                                  bf16=settings.bf16)
    _state["envs"] = {}


def _goal(policy, prompt: PromptSpec):
    from robomutual.policy.inference import TextPrompt, VisualPrompt

    if prompt.kind == "blind":
        return policy.blind_goal()
    if prompt.kind == "text":
        return TextPrompt(prompt.text)
    first, last = visual_prompt_frames(prompt)
    return VisualPrompt(first, last)


class Probe(Protocol):
    """Another task's success criterion on an environment's state (``envs.metaworld_env.SuccessProbe``)."""

    def reset(self, seed: int) -> None: ...

    def success(self, action: np.ndarray) -> bool: ...

    def close(self) -> None: ...


@dataclass
class Outcome:
    """Step-by-step success of one episode: its task's and, when guarded, the prompted task's."""

    guarded: bool
    revokes: bool = False  # a success of the prompted task revokes the episode task's (only where it implies it)
    steps: int = 0
    first_success: int | None = None
    last_success: bool = False
    prompt_first_success: int | None = None

    def update(self, success: bool, prompt_success: bool) -> None:
        self.steps += 1
        self.last_success = success
        if success and self.first_success is None:
            self.first_success = self.steps
        if prompt_success and self.prompt_first_success is None:
            self.prompt_first_success = self.steps

    @property
    def settled(self) -> bool:
        """Whether no later step can change the any-step score (when early stop may end the episode)."""
        if self.revokes:  # an A success is revoked by any later B success: only B's success settles it
            return self.prompt_first_success is not None
        return self.first_success is not None

    @property
    def revoked(self) -> bool:
        return self.revokes and self.prompt_first_success is not None

    @property
    def success_any(self) -> bool:
        return self.first_success is not None and not self.revoked

    @property
    def success_last(self) -> bool:
        return self.last_success and not self.revoked


def play_episode(env: Any, act: Callable[[dict, dict], np.ndarray], seed: int, init_state: int,
                 probe: Probe | None = None, early_stop: bool = False,
                 on_frame: Callable[[dict], None] | None = None, revokes: bool = True,
                 reads_next: Callable[[], bool] | None = None) -> Outcome:
    """One episode of ``env`` with actions ``act(obs, info)``; ``probe`` tracks the prompted task's success,
    which revokes the episode task's when ``revokes``.

    ``reads_next()`` (the policy's ``will_predict``) says whether the next ``act`` reads its observation; where
    it does not, an environment that can (``render_images``: Meta-World) skips rendering that step's cameras.
    Physics never depends on rendering, so outcomes are the same; with a receding horizon of 6 this renders a
    sixth of the steps, rendering being most of an evaluation step's cost. Never while recording frames.
    """
    lazy = reads_next is not None and on_frame is None and getattr(env, "render_images", False)
    try:
        return _play(env, act, seed, init_state, probe, early_stop, on_frame, revokes, reads_next if lazy else None)
    finally:
        if lazy:
            env.render_images = True  # the next user of the env (a video, another episode) gets images


def _play(env, act, seed, init_state, probe, early_stop, on_frame, revokes, reads_next) -> Outcome:
    runner = EpisodeRunner(env, probe, early_stop, on_frame, revokes)
    obs, info = runner.start(seed, init_state)
    while not runner.done:
        action = act(obs, info)
        obs, info = runner.step(action, None if reads_next is None else reads_next())
    return runner.outcome


class EpisodeRunner:
    """One episode, step by step: reset, then ``step(action)`` until ``done``; the outcome as ``play_episode``'s.

    ``play_episode`` drives it with a policy in the same process; the batched evaluation drives one per environment
    process, with the actions of one batched policy call (``robomutual.eval.batched``).
    """

    def __init__(self, env: Any, probe: Probe | None = None, early_stop: bool = False,
                 on_frame: Callable[[dict], None] | None = None, revokes: bool = True) -> None:
        self.env, self.probe, self.early_stop, self.on_frame = env, probe, early_stop, on_frame
        self.outcome = Outcome(guarded=probe is not None, revokes=probe is not None and revokes)
        self.done = False

    def start(self, seed: int, init_state: int) -> tuple[dict, dict]:
        # LIBERO: episode i starts from the task's i-th fixed initial state; Meta-World draws it from the seed
        obs, info = self.env.reset(seed=seed, options={"init_state": init_state})
        if self.probe is not None:
            self.probe.reset(seed)
        if self.on_frame is not None:
            self.on_frame(obs)
        self.done = self.env.max_steps <= 0
        return obs, info

    def step(self, action: np.ndarray, render_next: bool | None = None) -> tuple[dict, dict]:
        """Play ``action``; ``render_next`` False: the next step's action will not read this observation, so an
        environment that can skips rendering it (None: always render)."""
        if render_next is not None:
            self.env.render_images = render_next
        obs, _, terminated, truncated, info = self.env.step(action)
        outcome = self.outcome
        outcome.update(bool(info["is_success"]), self.probe is not None and self.probe.success(action))
        if self.on_frame is not None:
            self.on_frame(obs)
        self.done = ((self.early_stop and outcome.settled) or terminated or truncated
                     or outcome.steps >= self.env.max_steps)
        return obs, info


def _implied_by(job: EpisodeJob) -> tuple[str, ...]:
    from robomutual.envs.tasks import get_task

    return get_task(job.suite, job.task).success_implied_by


def _probe_for(job: EpisodeJob, env: Any) -> Probe | None:
    """The prompted task's probe for a wrong-control episode on Meta-World; None where there is none."""
    from robomutual.envs.metaworld_env import MetaWorldTaskEnv
    from robomutual.envs.tasks import get_task

    if job.control != "wrong" or not isinstance(env, MetaWorldTaskEnv):
        return None  # matched/blind need none; LIBERO has no shadow (recorded as prompt_guard=False)
    if job.prompt.source_task is None:
        raise ValueError(f"wrong-control episode {job.task}#{job.episode} has no prompted task (source_task)")
    family = get_task(job.suite, job.task).family
    if family is None or get_task(job.suite, job.prompt.source_task).family != family:
        # another scene (mt10/mt50): the prompted task's objects are not there to be judged; plain scoring,
        # recorded as prompt_guard=False
        return None
    probes = _state.setdefault("probes", {})
    key = (job.task, job.prompt.source_task)
    if key not in probes:
        probes[key] = env.success_probe(job.prompt.source_task)
    return probes[key]


def _close_policy() -> None:
    """Close a RemotePolicy's server connection (an in-process Policy has nothing to close)."""
    policy = _state.get("policy")
    if hasattr(policy, "close"):
        policy.close()


def _state_dim(policy) -> int | None:
    """The robot-state size the policy reads (an in-process policy's config, a server's metadata), or None."""
    if hasattr(policy, "model"):
        return int(policy.model.cfg.state_dim)
    metadata = getattr(getattr(policy, "client", None), "metadata", None) or {}  # a RemotePolicy's server
    shape = metadata.get("observation", {}).get("state", {}).get("shape")
    return int(shape[0]) if shape else None


def run_episode(job: EpisodeJob) -> EpisodeResult:
    from robomutual.envs.factory import make_env

    settings: WorkerSettings = _state["settings"]
    policy = _state["policy"]
    envs = _state["envs"]
    if job.task not in envs:
        envs[job.task] = make_env(job.suite, job.task, settings.image_size, settings.max_steps, _state_dim(policy))
    env = envs[job.task]
    policy.reset()
    goal = _goal(policy, job.prompt)
    probe = _probe_for(job, env)
    revokes = probe is not None and job.prompt.source_task in _implied_by(job)
    frames: list | None = [] if job.record_video else None
    outcome = play_episode(env, lambda obs, _info: policy.select_action(obs, goal), job.seed, job.episode, probe,
                           settings.early_stop, None if frames is None else lambda obs: frames.append(obs["agentview"]),
                           revokes, reads_next=lambda: policy.will_predict)
    return episode_result(job, outcome, settings.early_stop, frames)


def episode_result(job: EpisodeJob, outcome: Outcome, early_stop: bool, frames: list | None = None) -> EpisodeResult:
    guarded = outcome.guarded
    return EpisodeResult(
        job.task, job.episode, job.seed, job.control, job.prompt.kind, job.prompt.describe(), job.prompt.source_task,
        job.prompt.demo_seed, success_any=outcome.success_any,
        success_last=None if early_stop else outcome.success_last, first_success_step=outcome.first_success,
        steps=outcome.steps, task_success_any=outcome.first_success is not None, prompt_guard=guarded,
        prompt_revokes=outcome.revokes,
        prompt_task_success_any=(outcome.prompt_first_success is not None) if guarded else None,
        prompt_task_first_success_step=outcome.prompt_first_success, frames=frames)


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
            for env in [*_state.get("envs", {}).values(), *_state.get("probes", {}).values()]:
                env.close()
            _close_policy()
            _state.clear()
    else:
        ctx = mp.get_context("spawn")
        # group by task so a worker reuses its environments
        ordered = sorted(jobs, key=lambda j: (j.task, j.episode))
        with ctx.Pool(workers, initializer=_init, initargs=(settings,)) as pool:
            for result in pool.imap_unordered(run_episode, ordered, chunksize=1):
                results.append(result)
                bar.update(1)
            # the workers exit on their own (their finalizers close their server connections and release their
            # semaphores) rather than be terminated by leaving the `with`
            finish_pool(pool, grace_s=60.0)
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
