"""Scripted-expert demonstrations for the built-in suites, and the out-of-domain encoder corpus.

``robomutual demos --suite=ambiguous --num_demos=50`` writes one HDF5 file per task (layout in
``episode_file``). Episodes whose expert fails are dropped and another seed is tried. Work is spread over
processes one task at a time; every episode's seed derives from (seed, suite, task, attempt) only, so
the files do not depend on the number of workers. Finished task files are skipped when the command is
run again, and a killed run leaves only ``.partial`` files, which are redone.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import queue
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from robomutual.envs.episode_file import Episode, EpisodeFileWriter, complete_demo_count, recorded_env_args
from robomutual.envs.experts import make_expert
from robomutual.envs.metaworld_env import AGENT_CAMERA, WRIST_CAMERA, MetaWorldTaskEnv
from robomutual.envs.rendering import check_image_size
from robomutual.envs.tasks import SUITES, TaskSpec, get_task, suite_tasks
from robomutual.errors import InputError
from robomutual.pools import finish_pool

# Corpus cameras: the policy's third-person view (corner4) in half of the episodes, else one of the others; never
# the wrist view. The paper's corpus (Open-X, DROID, EPIC) is out of domain in its data, not necessarily in its
# viewpoint, and an encoder that never saw the policy's camera does not transfer to it from random init.
CORPUS_CAMERAS = (AGENT_CAMERA, "corner", "corner2", "corner3", "topview")
CORPUS_POLICY_CAMERA_SHARE = 0.5


def episode_seed(seed: int, task_key: str, attempt: int) -> int:
    """A 31-bit seed from (seed, task, attempt), independent of process scheduling."""
    digest = hashlib.sha256(f"{seed}/{task_key}/{attempt}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


@dataclass
class TaskJob:
    """Everything a worker needs to write one task's file."""

    spec: TaskSpec
    path: Path
    num_demos: int
    seed: int
    image_size: int
    max_steps: int
    max_attempts: int
    corpus: bool = False  # encoder corpus: one random camera per episode, training texts of the task
    cameras: tuple[str, ...] = CORPUS_CAMERAS

    @property
    def env_args(self) -> dict[str, object]:
        """What the file records about how it was made; a finished file made otherwise is not reused."""
        agent = (f"random:{','.join(self.cameras)}:policy_share={CORPUS_POLICY_CAMERA_SHARE}" if self.corpus
                 else AGENT_CAMERA)
        # the seed too: a finished file of another seed has other demos, and reusing it would make a "new seed"
        # replicate train on the old seed's data
        return {"type": "metaworld", "suite": self.spec.suite, "task": self.spec.name, "seed": self.seed,
                "image_size": self.image_size,
                "max_steps": self.max_steps, "agent_camera": agent,
                "wrist_camera": None if self.corpus else WRIST_CAMERA, "visible_sites": list(self.spec.visible_sites)}


def corpus_camera(cameras: tuple[str, ...], rng: np.random.Generator) -> str:
    """The policy camera with probability CORPUS_POLICY_CAMERA_SHARE, else one of the other cameras."""
    others = [c for c in cameras if c != AGENT_CAMERA]
    if AGENT_CAMERA in cameras and (not others or rng.random() < CORPUS_POLICY_CAMERA_SHARE):
        return AGENT_CAMERA
    return str(rng.choice(others))


@dataclass
class TaskResult:
    task: str
    path: str
    demos: int
    attempts: int
    successes: int
    steps: int
    seconds: float
    skipped: bool = False
    episode_lengths: list[int] = field(default_factory=list)

    @property
    def expert_success(self) -> float:
        return self.successes / self.attempts if self.attempts else float("nan")


def run_expert_episode(env: MetaWorldTaskEnv, seed: int, stop_on_success: bool = True) -> Episode:
    """Roll out the task's scripted expert from the reset drawn with ``seed`` (frames recorded before each step)."""
    expert = make_expert(env.spec_task.name)
    obs, info = env.reset(seed=seed)
    ep = Episode(seed=seed)
    for _ in range(env.max_steps):
        for name in ("agentview", "wrist"):
            if name in obs:
                ep.frames.setdefault(name, []).append(obs[name])
        ep.robot_states.append(obs["state"])
        ep.states.append(env.physics_state)
        ep.joint_states.append(env.physics_state[:7])
        action = np.clip(expert.get_action(info["expert_obs"]), -1.0, 1.0).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        ep.actions.append(action)
        ep.rewards.append(reward)
        if info["is_success"]:
            ep.success = True
            if stop_on_success:
                break
        if terminated or truncated:
            break
    return ep


_progress: mp.Queue | None = None


def _init_worker(progress: mp.Queue | None) -> None:
    global _progress
    _progress = progress


def generate_task(job: TaskJob) -> TaskResult:
    """Write one task file (or skip it if already complete)."""
    start = time.perf_counter()
    name = job.spec.key
    existing = complete_demo_count(job.path)
    if existing is not None:
        recorded = recorded_env_args(job.path)
        if recorded != job.env_args:
            raise InputError(f"{job.path} is a finished file made with other settings ({recorded}) than asked "
                             f"({job.env_args}); delete it to regenerate, or write to another folder")
    if existing is not None and existing >= job.num_demos:
        # a finished file with at least as many demos: its first num_demos demos are the ones asked for
        # (episode seeds depend only on the attempt number), so keep it
        if _progress is not None:
            _progress.put(job.num_demos)
        return TaskResult(name, str(job.path), existing, 0, 0, 0, 0.0, skipped=True)
    if existing is not None:
        raise InputError(f"{job.path} is a finished file with {existing} demos, fewer than the {job.num_demos} asked "
                         "for; delete it to regenerate, or write to another --out folder")
    rng = np.random.default_rng(episode_seed(job.seed, name, -1))
    env = MetaWorldTaskEnv(job.spec, image_size=job.image_size, agent_camera=AGENT_CAMERA,
                           wrist_camera=None if job.corpus else WRIST_CAMERA, max_steps=job.max_steps)
    writer = EpisodeFileWriter(job.path, job.spec.env_name, job.spec.instruction, job.env_args)
    attempts = successes = steps = 0
    lengths: list[int] = []
    try:
        while writer.num_demos < job.num_demos and attempts < job.max_attempts:
            seed = episode_seed(job.seed, name, attempts)
            attempts += 1
            if job.corpus:
                env.agent_camera = corpus_camera(job.cameras, rng)
            ep = run_expert_episode(env, seed)
            steps += len(ep)
            if not ep.success:
                continue
            successes += 1
            lengths.append(len(ep))
            if job.corpus:
                # never a held-out evaluation paraphrase (spec.eval_paraphrases): those are test prompts
                texts = job.spec.training_texts
                ep.attrs = {"language_instruction": str(rng.choice(texts)), "camera": env.agent_camera}
            writer.add(ep)
            if _progress is not None:
                _progress.put(1)
        if writer.num_demos < job.num_demos:
            raise RuntimeError(
                f"{name}: the expert succeeded in only {successes} of {attempts} episodes, fewer than the "
                f"{job.num_demos} demos asked for; raise --max_attempts_factor or lower --num_demos"
            )
        writer.close()
    except BaseException:
        writer.abort()
        raise
    finally:
        env.close()
    return TaskResult(name, str(job.path), writer.num_demos, attempts, successes, steps,
                      time.perf_counter() - start, episode_lengths=lengths)


def make_jobs(suite: str, out_dir: Path, num_demos: int, seed: int, image_size: int, max_steps: int | None,
              max_attempts_factor: float, tasks: list[str] | None = None, corpus: bool = False) -> list[TaskJob]:
    """One job per task; ``max_steps=None`` uses each task's own episode budget."""
    if suite not in SUITES:
        raise InputError(f"demos are generated for the built-in suites {SUITES}, not {suite!r}: LIBERO has no "
                         "scripted experts, so use its official datasets (see docs/data.md, section LIBERO environments)")
    check_image_size(image_size)
    if num_demos < 1:
        raise InputError(f"num_demos={num_demos} must be >= 1")
    specs = [get_task(suite, t) for t in tasks] if tasks else list(suite_tasks(suite))
    max_attempts = max(num_demos + 1, int(np.ceil(num_demos * max_attempts_factor)))
    return [TaskJob(s, Path(out_dir) / f"{s.name}_demo.hdf5", num_demos, seed, image_size, max_steps or s.max_steps,
                    max_attempts, corpus=corpus) for s in specs]


def run_jobs(jobs: list[TaskJob], workers: int, show_progress: bool = True) -> list[TaskResult]:
    """Run jobs in ``workers`` processes (0 or 1: in this process) with one progress bar over episodes."""
    from tqdm import tqdm

    total = sum(j.num_demos for j in jobs)
    bar = tqdm(total=total, unit="demo", desc="demos", disable=not show_progress, smoothing=0.1)
    results: list[TaskResult] = []
    if workers <= 1:
        class _Bar:  # the in-process progress channel
            def put(self, n: int) -> None:
                bar.update(n)
        _init_worker(_Bar())  # type: ignore[arg-type]
        try:
            results = [generate_task(j) for j in jobs]
        finally:
            _init_worker(None)
        bar.close()
        return results
    ctx = mp.get_context("spawn")  # fresh interpreters: no inherited GL contexts or torch thread pools
    progress = ctx.Queue()
    with ctx.Pool(processes=workers, initializer=_init_worker, initargs=(progress,), maxtasksperchild=4) as pool:
        pending = [pool.apply_async(generate_task, (j,)) for j in jobs]
        while pending:
            try:
                while True:
                    bar.update(progress.get(timeout=0.2))
            except queue.Empty:
                pass
            done = [p for p in pending if p.ready()]
            for p in done:
                results.append(p.get())  # re-raises a worker's error here
                pending.remove(p)
        finish_pool(pool)  # as in eval: workers that exit on their own leave no semaphores behind
        while not progress.empty():  # what is left, the workers' last updates included (they have exited)
            bar.update(progress.get())
    bar.close()
    order = {j.spec.key: i for i, j in enumerate(jobs)}
    return sorted(results, key=lambda r: order[r.task])


def summarize(results: list[TaskResult]) -> dict[str, object]:
    """What generation.json holds: per-task expert success, steps, time and file size."""
    fresh = [r for r in results if not r.skipped]
    steps = sum(r.steps for r in fresh)
    seconds = sum(r.seconds for r in fresh)
    sizes = {r.task: Path(r.path).stat().st_size for r in results if Path(r.path).is_file()}
    demos = sum(r.demos for r in results)
    return {
        "tasks": {r.task: {**asdict(r), "expert_success": r.expert_success, "bytes": sizes.get(r.task)} for r in results},
        "total_demos": demos,
        "total_bytes": sum(sizes.values()),
        "bytes_per_demo": sum(sizes.values()) / demos if demos else None,
        "worker_steps": steps,
        "worker_seconds": seconds,
    }


def write_summary(results: list[TaskResult], path: Path, wall_seconds: float) -> dict[str, object]:
    summary = summarize(results)
    summary["wall_seconds"] = wall_seconds
    fresh_steps = summary["worker_steps"]
    summary["steps_per_second_wall"] = fresh_steps / wall_seconds if wall_seconds > 0 and fresh_steps else None
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2) + "\n")
    return summary
