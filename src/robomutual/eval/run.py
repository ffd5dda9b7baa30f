"""``robomutual eval``: success of a trained policy on a suite, prompted with text or visual goals.

    robomutual eval --policy=<train run>/checkpoints/last --suite=ambiguous --prompt=visual \\
        --prompt_dataset=data/ambiguous_prompts_96px --episodes=10
    robomutual eval ... --prompt=text                       # canonical instructions
    robomutual eval ... --prompt=paraphrase                 # paraphrases never used in training
    robomutual eval ... --prompt=custom_text --instructions=my_prompts.json
    robomutual eval ... --control=wrong                     # another task of the same family's prompt
    robomutual eval ... --control=blind                     # zero goal vector
    robomutual eval --server=ws://127.0.0.1:8000 ...        # rollouts through a `robomutual serve`

Writes eval_info.json (per episode; per task and overall pc_success with 95% Wilson intervals, for both
protocols), videos of the first episodes of each task, and success.png.

Under ``--control=wrong`` on Meta-World an episode of task A prompted with B's prompt scores a success only if
A succeeded and B's own criterion was never met (``prompt_task_success_any``: B was done, the wrong prompt
followed); eval_info's ``prompt_task_guard`` says whether that guard applied (it does for the families of the
ambiguous suite; not on LIBERO or between the different scenes of mt10/mt50, which keep plain scoring).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from robomutual.data.keys import DataKeys
from robomutual.envs.demos import episode_seed
from robomutual.envs.tasks import get_task, suite_tasks
from robomutual.errors import InputError
from robomutual.eval.metrics import summarize
from robomutual.eval.plots import plot_success
from robomutual.eval.prompt_keys import prompt_keys
from robomutual.eval.prompt_overlap import check_prompts_held_out, prompt_fingerprints
from robomutual.eval.prompts import CONTROLS, PromptBank, PromptSpec, load_custom_texts, other_task_in_family
from robomutual.eval.rollout import EpisodeJob, EpisodeResult, WorkerSettings, run_episodes, write_video
from robomutual.policy.checkpoint import checkpoint_policy_config
from robomutual.policy.heads import check_sampler
from robomutual.prompt_projection import ProjectionConfig
from robomutual.runs import RunConfig, make_run_dir
from robomutual.runtime import BF16_SETTINGS, configure_threads, resolve_device


@dataclass
class EvalConfig(RunConfig):
    # Short name for the run; part of the output folder's name.
    name: str = "eval"
    # Policy checkpoint folder (a `checkpoints/<step>` or `checkpoints/last` of `robomutual train`).
    policy: str | None = None
    # Encoder folder; default: the one the policy records.
    encoder_dir: str | None = None
    # Built-in suite (ambiguous | mt10 | mt50) or LIBERO suite (libero_goal, ...) to roll out in.
    suite: str = "ambiguous"
    # Only these tasks of the suite (--tasks='[faucet-open,faucet-close]'); default: all.
    tasks: list[str] | None = None
    # visual | text | paraphrase | custom_text
    prompt: str = "visual"
    # matched | wrong (another task of the same family) | blind (no prompt: the policy's learned null goal, or a
    # zero goal for a policy trained without goal dropout)
    control: str = "matched"
    # Held-out demos for visual prompts (generated with another seed than the training demos).
    prompt_dataset: str | None = None
    # How to read --prompt_dataset (robomutual.data.keys): unset keys are the ones the policy was trained with.
    keys: DataKeys = field(default_factory=DataKeys)
    # Judge the policy on --prompt_dataset's held-out demos instead of rollouts (no simulator: real-robot data):
    # denoising loss and action error with each demo's own, its sibling task's and the null goal, per task, in both
    # prompt modalities (robomutual.eval.offline).
    offline: bool = False
    # --offline: frames drawn per task, from every step and (separately) from the first offline_early_frames steps.
    offline_frames: int = 256
    # --offline: the early steps of a demo, where the tasks of one scene start alike.
    offline_early_frames: int = 12
    # JSON file {task: [instructions...]} for prompt=custom_text.
    instructions: str | None = None
    # Episodes per task.
    episodes: int = 10
    # Steps per episode; default: each task's budget.
    max_steps: int | None = None
    # End an episode once its any-step outcome is fixed (its first success; for the wrong control, the prompted
    # task's first success); only the any-step success is then reported.
    early_stop: bool = False
    # Size the cameras render at (px, square); the policy resizes to its own input size.
    image_size: int = 96
    # ddpm | ddim; default: the sampler the checkpoint's config names (training is the same for both).
    sampler: str | None = None
    # ensemble (temporal ensembling of overlapping chunks, a prediction every step) | receding (execute a whole chunk, then predict).
    execution: str = "ensemble"
    # Prompts of the modality the policy was not trained on: as they are, or projected into its training goals
    # (robomutual.policy.goal_bank; --projection.mode=bank). With --server the server's setting applies.
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    # Processes running episodes (each renders with one thread).
    workers: int = 2
    # > 0: this many environments in as many processes, the policy in this process with one batched call per step
    # for all of them (robomutual.eval.batched; --workers is then unused). Same episodes and seeds as the per-worker
    # loop; chunks equal to float rounding.
    batch_envs: int = 0
    # Episodes per task saved as video.
    videos_per_task: int = 1
    # mp4 | gif.
    video_format: str = "mp4"
    # ws://host:port of a `robomutual serve` (instead of --policy): the rollouts ask it for action chunks.
    # Success equals in-process eval's exactly because the server runs each request alone: with --workers > 1
    # the server must run with --max_batch=1 (refused otherwise: batched rows agree only to float rounding, and
    # which rows share a batch depends on timing).
    server: str | None = None
    # The server's --token, when it has one.
    server_token: str | None = None
    # auto (CUDA when torch sees a GPU, else the CPU) | cpu | cuda | cuda:<index>: where each worker's policy runs.
    # Untested on a GPU so far (no GPU machine has been lent to this project's sessions).
    device: str = "auto"
    # auto (bf16 autocast of the policy's view encoders on a GPU that computes bf16; off on CPUs, where a batch of
    # one is slower in bf16) | true | false.
    bf16: str = "auto"

    def __post_init__(self) -> None:
        if self.bf16 not in BF16_SETTINGS:
            raise InputError(f"bf16={self.bf16!r} must be one of {BF16_SETTINGS}")
        if self.server is not None and not self.server.startswith(("ws://", "wss://")):
            raise InputError(f"server={self.server!r} must be a ws:// or wss:// address of `robomutual serve`")
        if self.server and self.control == "blind":
            raise InputError("control='blind' needs the policy in process (its null goal is not a prompt a server "
                             "takes): pass --policy instead of --server")
        if self.control not in CONTROLS:
            raise InputError(f"control={self.control!r} is not one of {CONTROLS}")
        if self.batch_envs < 0:
            raise InputError(f"batch_envs={self.batch_envs} must be >= 0 (0: the per-worker loop)")
        if self.offline and (self.projection.mode != "none" or self.bf16 != "auto"):
            raise InputError("--offline judges the policy's losses with the held-out demos' own goals of both "
                             "modalities, unprojected and in fp32: leave --projection.mode and --bf16 unset")
        if self.server and self.bf16 != "auto":
            raise InputError(f"--bf16={self.bf16} sets how the process holding the policy computes: start the server "
                             "with it (`robomutual serve --bf16=...`)")
        if self.server and self.projection.mode != "none":
            raise InputError(f"--projection.mode={self.projection.mode} projects in the process that holds the "
                             "policy: start the server with it (`robomutual serve --projection.mode=...`)")
        if self.batch_envs and self.server:
            raise InputError("--batch_envs batches the policy in this process: pass --policy, not --server (a server "
                             "batches its clients itself)")
        if self.offline_frames < 1 or self.offline_early_frames < 1:
            raise InputError(f"offline_frames={self.offline_frames} and offline_early_frames="
                             f"{self.offline_early_frames} must be >= 1")
        if self.episodes < 1:
            raise InputError(f"episodes={self.episodes} must be >= 1")
        if self.video_format not in ("mp4", "gif"):
            raise InputError(f"video_format={self.video_format!r} must be mp4 or gif")


def eval_seed(seed: int, task_key: str, episode: int) -> int:
    """Evaluation episodes draw from their own seed namespace, disjoint from demo generation's."""
    return episode_seed(seed, f"eval:{task_key}", episode)


def make_jobs(cfg: EvalConfig, server_meta: dict | None = None) -> list[EpisodeJob]:
    tasks = [get_task(cfg.suite, t) for t in cfg.tasks] if cfg.tasks else list(suite_tasks(cfg.suite))
    custom = load_custom_texts(cfg.instructions) if cfg.instructions else None
    keys = prompt_keys(cfg, server_meta) if cfg.prompt == "visual" and cfg.control != "blind" else DataKeys()
    bank = PromptBank(tasks, cfg.prompt, cfg.prompt_dataset, custom, keys) if cfg.control != "blind" else None
    jobs = []
    for spec in tasks:
        for ep in range(cfg.episodes):
            seed = eval_seed(cfg.seed, spec.key, ep)
            # each episode's own stream, so that episode i of a task gets the same prompt whatever the number of
            # episodes or tasks (a draw shared across episodes shifted every later task's prompts when a cell's
            # episodes were raised, and its re-run episodes then differed from the first run's)
            rng = np.random.default_rng(episode_seed(cfg.seed, f"prompt:{spec.key}", ep))
            if cfg.control == "blind":
                prompt = PromptSpec("blind")
            else:
                source = other_task_in_family(spec, tasks, ep) if cfg.control == "wrong" else spec.name
                prompt = bank.prompt(source, ep, rng)
                for _ in range(10):  # a visual prompt must never come from the evaluated episode itself
                    if prompt.demo_seed != seed:
                        break
                    prompt = bank.prompt(source, ep, rng)
                else:
                    raise InputError(f"every held-out demo of {source} has the evaluated episode's seed {seed}")
            jobs.append(EpisodeJob(spec.name, cfg.suite, ep, seed, prompt, cfg.control,
                                   record_video=ep < cfg.videos_per_task))
    return jobs


NO_GUARD_NOTE = ("not applied: the prompted task's success could not be probed (LIBERO environments have no "
                 "probe; tasks of different scenes share no objects), so a wrong-control success_any is the episode "
                 "task's plain success (following the wrong prompt may score where the tasks' criteria overlap)")


def _prompt_guard(results: list[EpisodeResult]) -> bool:
    guards = {r.prompt_guard for r in results}
    if len(guards) != 1:
        raise RuntimeError(f"some wrong-control episodes were guarded and some not ({len(results)} episodes): "
                           "one suite's environments must all have or all lack a success probe")
    return guards.pop()


def _summaries(rows: list[EpisodeResult], cfg: EvalConfig, guarded: bool) -> dict:
    """Wilson summaries of one group of episodes: success at any step, at the last step, prompted-task success."""
    out = {"success_any": summarize(r.success_any for r in rows)}
    if not cfg.early_stop:  # an early-stopped episode has no meaningful last step
        out["success_last"] = summarize(bool(r.success_last) for r in rows)
    if guarded:
        out["prompt_task_success_any"] = summarize(bool(r.prompt_task_success_any) for r in rows)
    return out


def eval_info(results: list[EpisodeResult], cfg: EvalConfig) -> dict:
    guarded = cfg.control == "wrong" and _prompt_guard(results)
    per_task = {}
    for task in sorted({r.task for r in results}):
        per_task[task] = _summaries([r for r in results if r.task == task], cfg, guarded)
    aggregated = _summaries(results, cfg, guarded)
    # the suite mean of per-task rates (equal weight per task), as the paper reports
    aggregated["pc_success"] = float(np.mean([v["success_any"]["pc_success"] for v in per_task.values()]))
    if cfg.control == "wrong":
        aggregated["prompt_task_guard"] = guarded
        if not guarded:
            aggregated["prompt_task_guard_note"] = NO_GUARD_NOTE
    return {"per_episode": [r.to_dict() for r in results], "per_task": per_task, "aggregated": aggregated,
            "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}}


def _server_metadata(cfg: EvalConfig) -> dict:
    """The server's metadata; refuses a --sampler the server does not use (it samples, not this process), and
    several workers against a server that batches (results would then depend on timing)."""
    from robomutual.serving.client import PolicyClient

    with PolicyClient(cfg.server, token=cfg.server_token) as client:
        meta = client.metadata
    served = meta.get("policy", {}).get("sampler")
    head = meta.get("policy", {}).get("head", "ddpm")
    if cfg.sampler and head != "ddpm":
        raise InputError(f"--sampler={cfg.sampler} chooses a ddpm head's sampler, but the server at {cfg.server} "
                         f"serves a {head!r} head: leave --sampler out")
    if cfg.sampler and cfg.sampler != served:
        raise InputError(f"--sampler={cfg.sampler} but the server at {cfg.server} samples with {served!r}; "
                         "leave --sampler out or restart the server with `robomutual serve --sampler=...`")
    server = meta.get("server")
    max_batch = server.get("max_batch") if isinstance(server, dict) else None
    if cfg.workers > 1 and max_batch != 1:
        said = f"--max_batch={max_batch}" if max_batch is not None else "no max_batch in its metadata"
        raise InputError(f"--workers={cfg.workers} against a server that may batch requests ({cfg.server}: {said}): "
                         "rows that share a batch agree with in-process eval only to float rounding, and which rows "
                         "share one depends on timing; use --workers=1 or start the server with --max_batch=1")
    return meta


def evaluate(cfg: EvalConfig) -> Path:
    if cfg.offline:
        from robomutual.eval.offline import offline_evaluate

        if cfg.server or not cfg.policy or not cfg.prompt_dataset:
            raise InputError("--offline=true needs --policy (a checkpoint folder, judged in process; not --server) and "
                             "--prompt_dataset (held-out demos of the policy's tasks, never trained on)")
        run_dir = make_run_dir("eval", cfg)
        offline_evaluate(cfg, run_dir)
        print(f"offline evaluation -> {run_dir / 'offline_eval.md'}")
        return run_dir
    if bool(cfg.policy) == bool(cfg.server):
        raise InputError("pass one of --policy (a checkpoint folder of `robomutual train`, evaluated in process) "
                         "or --server (a ws:// address of `robomutual serve`)")
    server_meta = _server_metadata(cfg) if cfg.server else None
    policy_cfg = checkpoint_policy_config(cfg.policy) if cfg.policy else None  # read once, for both checks below
    if policy_cfg is not None and cfg.sampler:  # here, not in the pool's initializer: a failed worker is respawned
        check_sampler(policy_cfg, cfg.sampler)
    jobs = make_jobs(cfg, server_meta)
    if policy_cfg is not None and cfg.prompt_dataset and cfg.prompt == "visual" and cfg.control != "blind":
        # projected into a text-trained policy's goals, a training demo's frames look up their own bank row:
        # refused; used as they are (or by a visual-trained policy, which never projects them), a training demo's
        # goal is one the policy was fit on: said loudly (the grid's LIBERO protocol without prompt datasets does it)
        projects = cfg.projection.mode != "none" and policy_cfg.train_modality in ("text", "labelled")
        check_prompts_held_out(cfg.policy, prompt_fingerprints(cfg.prompt_dataset, prompt_keys(cfg, server_meta)),
                               refuse=projects, why=f"--projection.mode={cfg.projection.mode} would look them up in "
                               "the policy's goal bank" if projects else "they score goals the policy was fit on")
    shown = replace(cfg, server_token="<redacted>") if cfg.server_token else cfg  # saved files keep no secret
    run_dir = make_run_dir("eval", shown)
    if server_meta is not None:
        (run_dir / "server_metadata.json").write_text(json.dumps(server_meta, indent=2) + "\n")
    device = "cpu" if cfg.server else str(resolve_device(cfg.device))  # a server samples on its own device
    settings = WorkerSettings(cfg.policy or "", cfg.encoder_dir, cfg.image_size, cfg.max_steps, cfg.early_stop,
                              cfg.sampler, cfg.execution, server=cfg.server, server_token=cfg.server_token,
                              device=device, projection=cfg.projection, bf16=cfg.bf16)
    if cfg.batch_envs > 0:
        from robomutual.eval.batched import run_episodes_batched

        results = run_episodes_batched(jobs, settings, cfg.batch_envs, threads=configure_threads(cfg.threads))
    else:
        results = run_episodes(jobs, settings, cfg.workers)
    for r in results:
        if r.frames:
            write_video(r.frames, run_dir / "videos" / f"{r.task}_ep{r.episode}.{cfg.video_format}")
    info = eval_info(results, shown)
    (run_dir / "eval_info.json").write_text(json.dumps(info, indent=2) + "\n")
    label = f"{cfg.prompt}" + ("" if cfg.control == "matched" else f" ({cfg.control})")
    plot_success({label: info}, run_dir / "success.png")
    agg = info["aggregated"]
    last = f", last step {agg['success_last']['pc_success']:.1f}%" if "success_last" in agg else ""
    followed = (f", prompted task done {agg['prompt_task_success_any']['pc_success']:.1f}%"
                if "prompt_task_success_any" in agg else "")
    print(f"{cfg.suite} / prompt={cfg.prompt} control={cfg.control}: success at any step "
          f"{agg['success_any']['pc_success']:.1f}%{last}{followed} over {len(results)} episodes -> "
          f"{run_dir / 'eval_info.json'}")
    if cfg.control == "wrong" and not agg["prompt_task_guard"]:
        print(f"  wrong-control guard {NO_GUARD_NOTE}")
    return run_dir
