"""Batched evaluation (``robomutual eval --batch_envs=N``): N environments in N processes, one policy call per step.

The policy lives in this process, on its device. Each of N environment processes plays one episode at a time
(``rollout.EpisodeRunner``: the same reset, probe, early stop and lazy rendering as the per-worker loop); every
step this process gathers the observations of the episodes whose chunk executor needs a prediction, samples all
their chunks in ONE batched call (``serving.sampler.sample_rows``, one noise generator per row, seeded per episode
as ``Policy.reset`` seeds it, so a row's chunk does not depend on the batch it shares), and sends each
environment its action. A finished episode's slot takes the next job. The environments wait while the policy
samples and the policy waits while they step, so on a 2-core CPU the per-worker loop (which overlaps the two across
its workers) is as fast or faster (``benchmarks/eval_batched.py``: 0.61-0.98x); batching is for a policy on a GPU beside
many CPU cores (not measured yet).

Results equal the per-worker loop's episode for episode up to float rounding of batched convolutions (a row of a
batch agrees with batch 1 to about 1e-6), which can flip an episode that sits on a success threshold.
"""

from __future__ import annotations

import multiprocessing as mp
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from robomutual.errors import InputError
from robomutual.eval.env_process import env_process
from robomutual.eval.rollout import EpisodeJob, EpisodeResult, WorkerSettings


@dataclass
class _Slot:
    """An environment process and the episode it plays."""

    conn: object
    process: object
    job: EpisodeJob | None = None
    executor: object = None
    generator: torch.Generator | None = None
    goal: torch.Tensor | None = None
    obs: dict | None = None
    last_task: str | None = None


class _Pending:
    """The jobs left, by task: a slot takes its last task's next episode while there is one (its process keeps that
    task's environment: building one costs about 0.6 s), else one of the task with the most episodes left."""

    def __init__(self, jobs: list[EpisodeJob]) -> None:
        self.by_task: dict[str, deque[EpisodeJob]] = {}
        for job in sorted(jobs, key=lambda j: (j.task, j.episode)):
            self.by_task.setdefault(job.task, deque()).append(job)

    def __bool__(self) -> bool:
        return any(self.by_task.values())

    def __len__(self) -> int:
        return sum(len(q) for q in self.by_task.values())

    def take(self, last_task: str | None) -> EpisodeJob:
        task = last_task if self.by_task.get(last_task) else max(self.by_task, key=lambda t: len(self.by_task[t]))
        return self.by_task[task].popleft()


def _goal_vector(policy, prompt) -> torch.Tensor:
    from robomutual.eval.rollout import _goal

    goal = _goal(policy, prompt)
    return goal if isinstance(goal, torch.Tensor) else policy.goal_vector(goal)


def run_episodes_batched(jobs: list[EpisodeJob], settings: WorkerSettings, envs: int, threads: int = 2,
                         progress: bool = True) -> list[EpisodeResult]:
    """Every job's result, playing ``envs`` episodes at a time with one batched policy call per step."""
    from tqdm import tqdm

    from robomutual.policy.execution import ChunkExecutor
    from robomutual.policy.inference import Policy
    from robomutual.serving.sampler import sample_rows

    if envs < 1:
        raise InputError(f"batch_envs={envs} must be >= 1")
    # EvalConfig refuses --batch_envs with --server: this path loads the policy here
    torch.set_num_threads(threads)
    policy = Policy.from_pretrained(settings.policy_path, encoder_dir=settings.encoder_dir, sampler=settings.sampler,
                                    execution=settings.execution, device=settings.device,
                                    projection=settings.projection, bf16=settings.bf16)
    model = policy.model
    pending = _Pending(jobs)
    ctx = mp.get_context("spawn")
    slots: list[_Slot] = []
    results: list[EpisodeResult] = []
    bar = tqdm(total=len(jobs), desc=f"eval ({min(envs, len(pending))} envs, batched)", unit="episode",
               disable=not progress)

    def start(slot: _Slot) -> None:
        slot.job = pending.take(slot.last_task)
        slot.last_task = slot.job.task
        slot.executor = ChunkExecutor(settings.execution)
        slot.generator = torch.Generator().manual_seed(policy.seed)  # as Policy.reset seeds every episode
        slot.goal = _goal_vector(policy, slot.job.prompt)
        slot.conn.send(("start", slot.job))

    try:
        for _ in range(min(envs, len(pending))):
            parent, child = ctx.Pipe()
            process = ctx.Process(target=env_process, args=(child, settings, model.cfg.state_dim), daemon=True)
            process.start()
            child.close()  # the child's end lives in the child only: its death then reads as end-of-file here
            slots.append(_Slot(parent, process))
        for slot in slots:
            start(slot)
        for slot in slots:
            slot.obs = _reply(slot)[1]
        while any(slot.job is not None for slot in slots):
            active = [slot for slot in slots if slot.job is not None]
            asking = [slot for slot in active if slot.executor.will_predict]
            chunks = {}
            if asking:
                agents, wrists, states = zip(*(policy.observation_tensors(s.obs) for s in asking), strict=True)
                out = sample_rows(model, agents, wrists, states, [s.goal for s in asking],
                                  [s.generator for s in asking], policy.sampler).cpu()
                chunks = {id(s): out[i] for i, s in enumerate(asking)}
            for slot in active:
                action = slot.executor.step(lambda slot=slot, chunks=chunks: chunks[id(slot)])
                slot.conn.send(("step", np.asarray(action), slot.executor.will_predict))
            for slot in active:
                kind, payload = _reply(slot)
                if kind == "obs":
                    slot.obs = payload
                    continue
                results.append(payload)
                bar.update(1)
                slot.job = None
                if pending:
                    start(slot)
                    slot.obs = _reply(slot)[1]
    finally:
        bar.close()
        _shut_down(slots)
    return sorted(results, key=lambda r: (r.task, r.episode))


def _shut_down(slots: list[_Slot], grace_s: float = 30.0) -> None:
    """Ask every environment process to exit, then wait for all of them against one deadline, then terminate the
    rest (after an error some may be blocked sending a reply nobody reads)."""
    import time

    for slot in slots:
        try:
            slot.conn.send(("close",))
        except (BrokenPipeError, OSError):
            pass
        slot.conn.close()
    deadline = time.monotonic() + grace_s
    for slot in slots:
        slot.process.join(timeout=max(0.0, deadline - time.monotonic()))
    for slot in slots:
        if slot.process.is_alive():
            slot.process.terminate()
            slot.process.join(timeout=5)


def _reply(slot: _Slot) -> tuple[str, object]:
    from multiprocessing.connection import wait

    where = f"episode {slot.job.task}#{slot.job.episode}"
    if not wait([slot.conn, slot.process.sentinel], 600):
        raise RuntimeError(f"environment process {slot.process.pid} did not answer in 600 s ({where})")
    try:
        return slot.conn.recv()
    except EOFError as exc:
        slot.process.join(timeout=5)
        raise RuntimeError(f"environment process {slot.process.pid} died during {where} (exit code "
                           f"{slot.process.exitcode}; its traceback is above)") from exc
