"""``robomutual quickstart``: the whole method end to end on the built-in benchmark, offline.

1. scripted-expert demos of the ``ambiguous`` suite (training data), a held-out set for visual prompts and
   the encoder corpus (Meta-World's 48 MT50 tasks in their native form, several cameras, training texts only);
2. DecisionNCE-T pretraining of the visual tower on the corpus;
3. the gap statistics, fitted on the corpus (the paper's D_O, never the evaluation texts); the embedding cache
   of the training demos; the encoder checks on the held-out prompt demos; the gap figures;
4. the policy, trained on VISUAL goals only;
5. evaluation with visual prompts, text prompts, held-out paraphrases (both also projected into the policy's
   training goals, ``robomutual.policy.goal_bank``), and the wrong / blind controls;
6. report.md with the results table (95% Wilson intervals), the targets, and the figures.

Evaluation texts (the held-out paraphrases, ``TaskSpec.eval_paraphrases``) reach nothing but evaluation.

``--tiny=true`` runs the same path at toy size (2 tasks, a few steps) in well under a minute.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from robomutual.embed import embed_dataset
from robomutual.encoders.multimodal import EncoderConfig, MultimodalEncoder
from robomutual.envs.benchmark_data import BenchmarkData, prepare
from robomutual.envs.tasks import suite_tasks
from robomutual.errors import InputError
from robomutual.eval.encoder_checks import prompt_retrieval
from robomutual.eval.metrics import kept_fraction, paired_bootstrap
from robomutual.eval.plots import plot_success
from robomutual.eval.run import EvalConfig, evaluate
from robomutual.gap.reducer import GapConfig, GapReducer
from robomutual.gap.report import fit_stats, write_report
from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.data import GOAL_PAIRINGS
from robomutual.policy.train import TrainConfig, train
from robomutual.presets import preset_field
from robomutual.pretrain.train import (
    PRETRAIN_RECIPES,
    PretrainConfig,
    pretrain,
    pretrain_encoder,
)
from robomutual.prompt_projection import ProjectionConfig
from robomutual.runs import RunConfig, make_run_dir
from robomutual.runtime import configure_threads, machine_description, matmul_gflops, native_bf16

CONDITIONS = {  # label -> (prompt kind, control, output folder, projection of the other modality's prompts)
    "visual": ("visual", "matched", "visual", "none"),
    "text": ("text", "matched", "text", "none"),
    "paraphrase": ("paraphrase", "matched", "paraphrase", "none"),
    # the same texts projected into the policy's training goals (robomutual.policy.goal_bank; beyond the paper)
    "text, projected": ("text", "matched", "text_projected", "bank"),
    "paraphrase, projected": ("paraphrase", "matched", "paraphrase_projected", "bank"),
    "wrong (visual)": ("visual", "wrong", "wrong_visual", "none"),
    "blind": ("visual", "blind", "blind", "none"),
}
# the labels whose kept fraction (cross - blind) / (visual - blind) the report shows
CROSS_MODAL = ("text", "paraphrase", "text, projected", "paraphrase, projected")
# The targets (issue 40), checked in the report: condition -> (what, threshold as a share of visual or absolute)
TARGETS = {"visual": (">=", 85.0), "text": (">= x visual", 0.85), "text, projected": (">= x visual", 0.95),
           "paraphrase, projected": (">= x visual", 0.85), "wrong (visual)": ("<= x visual", 0.15)}
VISUAL_MINUS_BLIND_TARGET = 40.0  # points: what the prompt buys over no prompt
KEPT_TARGET = 0.8  # of what the prompt buys, the share a change of modality or wording keeps (issue 28)
TASK_TARGET = 50.0  # every task's success with visual prompts
TIME_TARGET_MIN = 30.0  # the whole first run on fresh data, on a 2-core CPU in fp32
ENCODER_TARGETS = {"collapsed/visual_to_text_top1": 0.80, "raw/visual_to_visual_family_top1": 0.95}
# The encoder's own ResNet, frozen, its features cached (`cpu_frozen`), with the regression head: on validation
# episodes (eval seed 1000, which no reported evaluation uses; docs/ladder.md) it scored visual 73 / text 79 / blind 33
# against the trained convnet's 76 / 69 / 40 with the same head (100 episodes each: what the prompt buys +40 vs +36,
# text's kept fraction 1.15 vs 0.81) and trains in 357 s instead of 839. With the epsilon head the convnet had
# transferred better (kept 0.69 vs 0.35), which is why it was the default until 2026-12-21.
POLICY_PROFILE = "cpu_frozen"
# The action head (robomutual.policy.heads), chosen at rung 0 of the ladder on its VALIDATION episodes (a seed
# namespace no evaluation uses; docs/ladder.md, "Action heads"): the highest success there, the cheaper head on a tie
POLICY_HEAD = {"head": "regression"}
# What each head's quickstart policy adds: noise draws per observation for the heads that draw noise (the image
# encoders run once per sample, the network learns from 8x the (noise, action) pairs; at rung 0 this alone lifted the
# epsilon head from 65.5% to 81.5%); the regression head draws none and is a 512-wide MLP with the L1 loss, as chosen
# at rung 0
HEAD_DEFAULTS = {"ddpm": {"noise_samples": 8}, "flow": {"noise_samples": 8},
                 "regression": {"noise_samples": 1, "mlp_width": 512, "regression_loss": "l1"}}


# the fields that say which head a policy has and how it is trained and sampled (--tiny keeps them)
HEAD_FIELDS = ("head", "prediction", "noise_samples", "regression_loss", "flow_steps", "flow_time", "sampler")


def quickstart_policy(**given: object) -> PolicyConfig:
    """The quickstart's policy config: POLICY_PROFILE, POLICY_HEAD and the head's defaults, under the fields
    ``given`` (a --policy.head flag takes that head's defaults; the default head's other settings are dropped)."""
    head = {"head": given["head"]} if "head" in given else POLICY_HEAD
    return PolicyConfig(**{"profile": POLICY_PROFILE, **head, **HEAD_DEFAULTS[head["head"]], **given})


@dataclass
class QuickstartConfig(RunConfig):
    # Short name for the run; part of the output folder's name.
    name: str = "quickstart"
    # Toy sizes (2 tasks, 2 demos, 32 px, a few steps) to check the whole path quickly.
    tiny: bool = False
    # Training demos per task (scripted experts).
    num_demos: int = 50
    # Held-out demos per task whose goals are the visual prompts of evaluation (never trained on).
    prompt_demos: int = 10
    # Demos per MT50 task in the encoder corpus.
    corpus_demos: int = 10
    # Size the demos are rendered at (px, square).
    image_size: int = 96
    # Processes that render demos and run evaluation episodes.
    workers: int = 2
    encoder: EncoderConfig = preset_field(pretrain_encoder)
    # DecisionNCE pretraining steps of the visual tower.
    pretrain_steps: int = 400
    # Frame pairs per pretraining step.
    pretrain_batch: int = 64
    # The pretraining recipe (robomutual.pretrain.train.PRETRAIN_RECIPES): scratch is what works from random init
    # (same-instruction masking, a learned temperature, (first, last) frame pairs, mild augmentation: docs/results.md,
    # "Encoder recipe"); decisionnce is DecisionNCE's settings.
    pretrain_recipe: str = "scratch"
    # bf16 autocast in pretraining: auto (where the CPU computes bf16 natively: AVX512-BF16 or AMX) | true | false
    # (false: the fp32 path a CPU without native bf16 takes; it was 0.47x as fast emulated, docs/results.md)
    pretrain_bf16: str = "auto"
    gap: GapConfig = field(default_factory=GapConfig)
    # `profile`, `head` and the head's `noise_samples` default to POLICY_PROFILE, POLICY_HEAD and HEAD_DEFAULTS here
    # (see __post_init__)
    policy: PolicyConfig = preset_field(quickstart_policy)
    # Policy training steps.
    policy_steps: int = 2500
    # Observations per policy training step (each with policy.noise_samples noise draws).
    policy_batch: int = 64
    # EMA of the weights with diffusion_policy's warm-up (decay 1 - (1 + step)^-0.75, at most 0.9999); the EMA
    # weights are what the checkpoint serves
    policy_ema: float = 0.9999
    # EMA warm-up power: the decay is 1 - (1 + step)^-power, capped at policy_ema.
    policy_ema_power: float = 0.75
    # a quarter of every batch from the first 12 steps of the demos, where the two tasks of a family differ
    # only in their goal
    policy_early_frames: int = 12
    # Share of every batch drawn from the first policy_early_frames steps of the demos.
    policy_early_fraction: float = 0.25
    # which demo's visual goal a training frame gets: own | task (TrainConfig.goal_pairing)
    policy_goal_pairing: str = "own"
    # Evaluation episodes per task and condition.
    eval_episodes: int = 10
    # the scripted experts take ~55 steps; every success of the policies measured while tuning came by step 80
    eval_max_steps: int = 120
    # receding horizon acts on a whole chunk per prediction: 6x fewer policy calls than temporal ensembling
    eval_execution: str = "receding"
    # end an episode once its any-step outcome is fixed (only the any-step protocol is then reported)
    eval_early_stop: bool = True
    # Datasets are kept here between runs, so a second quickstart resumes instead of regenerating.
    data_root: Path = Path("data")

    def __post_init__(self) -> None:
        super().__post_init__()  # the --policy.* and --encoder.* flags on top of the quickstart's policy and encoder
        self.pretrain_bf16 = str(self.pretrain_bf16).lower()  # the command line's false arrives as 'False'
        if self.pretrain_bf16 not in ("auto", "true", "false"):
            raise InputError(f"pretrain_bf16={self.pretrain_bf16!r} must be auto, true or false")
        if self.policy_goal_pairing not in GOAL_PAIRINGS:  # refused now, not after the data stage
            raise InputError(f"policy_goal_pairing={self.policy_goal_pairing!r} is not one of {GOAL_PAIRINGS}")
        if self.pretrain_recipe not in PRETRAIN_RECIPES:  # refused now, not after the data stage
            raise InputError(f"pretrain_recipe={self.pretrain_recipe!r} is not one of {tuple(PRETRAIN_RECIPES)}")
        if self.tiny:
            self.num_demos, self.prompt_demos, self.corpus_demos, self.image_size = 2, 1, 2, 32
            self.encoder = EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)
            self.pretrain_steps, self.pretrain_batch = 3, 4
            self.gap = GapConfig(delete_k=16)
            head = {k: getattr(self.policy, k) for k in HEAD_FIELDS}  # the run's head, as the full run has it
            self.policy = PolicyConfig(profile="custom", backbone="convnet", conv_widths=(8, 16), image_size=32,
                                       chunk=4, mlp_width=64, mlp_blocks=1, diffusion_steps=5, ddim_steps=3,
                                       time_dim=32, bf16=False, channels_last=False, goal_proj_dim=16,
                                       goal_to_denoiser=True, goal_dropout=0.1, **head)
            self.policy_steps, self.policy_batch = 2, 4
            self.eval_episodes, self.eval_max_steps = 1, 3


def _stage(number: int, text: str) -> float:
    print(f"[quickstart {number}/6] {text}", flush=True)
    return time.perf_counter()


def quickstart(cfg: QuickstartConfig) -> Path:
    threads = configure_threads(cfg.threads)
    run_dir = make_run_dir("quickstart", cfg)
    started = time.perf_counter()
    tasks = ["drawer-open", "drawer-close"] if cfg.tiny else None
    size = cfg.image_size
    data = BenchmarkData.at(cfg.data_root, "ambiguous", size)
    demos_dir, prompts_dir, corpus_dir = data.demos, data.prompts, data.corpus
    # the machine's speed that day, beside the wall times (the same CPU runs slower when anything else runs)
    report: dict[str, object] = {"seed": cfg.seed, "seconds": {}, "machine": {**machine_description(),
                                                            "fp32_matmul_gflops": round(matmul_gflops(), 1)}}
    seconds = report["seconds"]

    t = _stage(1, f"demos of the ambiguous suite -> {data.demos}, held-out prompt demos -> {data.prompts}, "
                  f"out-of-domain encoder corpus -> {data.corpus}")
    report.update(prepare(data, "ambiguous", cfg.num_demos, cfg.prompt_demos, cfg.corpus_demos, cfg.image_size,
                          cfg.seed, cfg.workers, run_dir, tasks=tasks,
                          corpus_tasks=["drawer-open", "reach"] if cfg.tiny else None))
    seconds["data"] = time.perf_counter() - t

    t = _stage(2, f"DecisionNCE pretraining, {cfg.pretrain_steps} steps")
    pretrain_in_bf16 = not cfg.tiny and (cfg.pretrain_bf16 == "true" or (cfg.pretrain_bf16 == "auto" and native_bf16()))
    report["machine"]["pretrain_precision"] = "bf16" if pretrain_in_bf16 else "fp32"
    pretrain_dir = pretrain(PretrainConfig(datasets=[str(corpus_dir)], encoder=cfg.encoder, steps=cfg.pretrain_steps,
                                           batch_size=cfg.pretrain_batch, output_dir=run_dir / "pretrain",
                                           bf16=pretrain_in_bf16, channels_last=not cfg.tiny,
                                           threads=threads,
                                           seed=cfg.seed, preload=True, num_workers=0, recipe=cfg.pretrain_recipe))
    seconds["pretrain"] = time.perf_counter() - t

    t = _stage(3, "gap statistics on the corpus, embedding cache, encoder checks on held-out demos, figures")
    encoder_dir = pretrain_dir / "encoder"
    encoder = MultimodalEncoder.load(encoder_dir)
    # the statistics come from the corpus (the paper's D_O): never from the evaluated prompts or texts
    stats = fit_stats(embed_dataset(encoder, corpus_dir))
    stats_path = stats.save(run_dir / "gap_stats_corpus.safetensors")
    embeddings = embed_dataset(encoder, demos_dir)
    embeddings_path = embeddings.save(run_dir / "embeddings.safetensors")
    gap = write_report(embeddings, stats, cfg.gap, run_dir / "gap", seed=cfg.seed)
    report["retrieval"] = {c: m["retrieval"] for c, m in gap["by_collapse"].items()}
    specs = [s for s in suite_tasks("ambiguous") if tasks is None or s.name in tasks]
    report["encoder_checks"] = prompt_retrieval(encoder, embeddings, embed_dataset(encoder, prompts_dir, paraphrases=False),
                                                GapReducer(cfg.gap, stats), specs)
    seconds["embed_gap"] = time.perf_counter() - t

    t = _stage(4, f"policy on VISUAL goals only, {cfg.policy_steps} steps")
    train_dir = train(policy_train_config(cfg, demos_dir, embeddings_path, encoder_dir, stats_path, run_dir / "train",
                                          threads, modality="visual"))
    report["goal_check"] = _last_goal_check(train_dir)
    seconds["train"] = time.perf_counter() - t

    t = _stage(5, "evaluation: " + ", ".join(CONDITIONS))
    results = {}
    for label, (prompt, control, folder_name, projection) in CONDITIONS.items():
        folder = evaluate(policy_eval_config(cfg, train_dir / "checkpoints" / "last", prompts_dir, prompt, control,
                                             run_dir / "eval" / folder_name, ProjectionConfig(projection), tasks=tasks))
        results[label] = json.loads((folder / "eval_info.json").read_text())
    plot_success(results, run_dir / "success.png")
    if not cfg.eval_early_stop:
        plot_success(results, run_dir / "success_last_step.png", protocol="success_last")
    report["eval"] = {label: {"mean_pc_success": info["aggregated"]["pc_success"],
                              "success_any": info["aggregated"]["success_any"],
                              "success_last": info["aggregated"].get("success_last"),
                              "prompt_task_success_any": info["aggregated"].get("prompt_task_success_any"),
                              "per_task": {k: v["success_any"]["pc_success"] for k, v in info["per_task"].items()}}
                      for label, info in results.items()}
    report["prompt_gain"] = prompt_gain(results, cfg.seed)
    seconds["eval"] = time.perf_counter() - t
    seconds["total"] = time.perf_counter() - started
    _stage(6, "report")
    (run_dir / "report.json").write_text(json.dumps(_nan_to_none(report), indent=2) + "\n")
    (run_dir / "report.md").write_text(_markdown(cfg, report, gap))
    print(f"[quickstart] done in {seconds['total'] / 60:.1f} min: {run_dir / 'report.md'}")
    return run_dir


def policy_train_config(cfg: QuickstartConfig, demos_dir: Path, embeddings_path: Path, encoder_dir: Path,
                        stats_path: Path, output_dir: Path, threads: int, modality: str = "visual") -> TrainConfig:
    """The quickstart's policy training run (its budget, EMA and early-frame sampling) on goals of ``modality``;
    benchmarks reuse it to train the quickstart's policy on either modality."""
    # a copy, not dataclasses.replace: replace re-runs __init__ with every field, which marks them all as set by
    # the caller (presets.explicit_fields), so training would refuse, e.g., a frozen tower's image size it now adopts
    policy = copy.deepcopy(cfg.policy)
    policy.train_modality, policy.gap = modality, cfg.gap
    return TrainConfig(dataset=str(demos_dir), embeddings=str(embeddings_path), encoder_dir=str(encoder_dir),
                       gap_stats=str(stats_path), policy=policy, steps=cfg.policy_steps,
                       batch_size=cfg.policy_batch, warmup_steps=min(500, cfg.policy_steps // 10),
                       ema=cfg.policy_ema, ema_power=cfg.policy_ema_power if cfg.policy_ema > 0 else 0.0,
                       save_every=cfg.policy_steps, early_frames=cfg.policy_early_frames,
                       early_fraction=cfg.policy_early_fraction, goal_pairing=cfg.policy_goal_pairing,
                       output_dir=output_dir, threads=threads,
                       seed=cfg.seed)


def policy_eval_config(cfg: QuickstartConfig, checkpoint: Path, prompts_dir: Path, prompt: str, control: str,
                       output_dir: Path, projection: ProjectionConfig, tasks: list[str] | None = None,
                       **overrides: object) -> EvalConfig:
    """The quickstart's evaluation of one condition (its episodes, steps, execution, early stop and seed), held-out
    prompt demos from ``prompts_dir``; benchmarks reuse it with ``overrides`` (e.g. more episodes, no videos)."""
    settings = dict(tasks=tasks, episodes=cfg.eval_episodes, max_steps=cfg.eval_max_steps, image_size=cfg.image_size,
                    execution=cfg.eval_execution, early_stop=cfg.eval_early_stop, workers=cfg.workers, seed=cfg.seed)
    return EvalConfig(policy=str(checkpoint), prompt=prompt, control=control, prompt_dataset=str(prompts_dir),
                      output_dir=output_dir, projection=projection, **{**settings, **overrides})


def _nan_to_none(value: object) -> object:
    """NaN as JSON null (strict JSON readers refuse NaN): an undefined kept fraction, for one."""
    if isinstance(value, float) and value != value:
        return None
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_nan_to_none(v) for v in value]
    return value


def prompt_gain(results: dict[str, dict], seed: int) -> dict[str, list[float]]:
    """What the prompt buys over the blind control, with 95% paired bootstrap intervals over the episodes (every
    condition runs the same (task, episode) initial states): visual minus blind in points, and the kept fraction
    (cross - blind) / (visual - blind) of text prompts and held-out paraphrases, as they are and projected into the
    policy's training goals. A kept fraction is NaN (undefined)
    unless the gain's interval lies above 0: a ratio over a gain that may be 0 has no meaningful interval."""
    outcomes = {label: {(e["task"], e["episode"]): bool(e["success_any"]) for e in info["per_episode"]}
                for label, info in results.items() if label in ("visual", "blind", *CROSS_MODAL)}
    if "visual" not in outcomes or "blind" not in outcomes:
        return {}
    out = {"visual_minus_blind": list(paired_bootstrap(outcomes, lambda r: r["visual"] - r["blind"], seed=seed))}
    gain_above_zero = out["visual_minus_blind"][1] > 0
    for label in CROSS_MODAL:
        if label in outcomes:
            out[f"kept_{label}"] = (list(paired_bootstrap(outcomes, kept_fraction(label, "visual", "blind"), seed=seed))
                                    if gain_above_zero else [float("nan")] * 3)
    return out


def _last_goal_check(train_dir: Path) -> dict[str, float] | None:
    """The last goal-check record of a training run's history.jsonl (None if it logged none)."""
    path = train_dir / "history.jsonl"
    records = [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []
    checked = [r for r in records if "goal_check/gap" in r]
    return {k: v for k, v in checked[-1].items() if k.startswith("goal_check/") or k == "step"} if checked else None


PREDICTION_NAMES = {"epsilon": "epsilon", "sample": "x0", "v_prediction": "v"}


def head_name(policy: PolicyConfig) -> str:
    """The action head as a reader names it: `ddpm` (epsilon) / `ddpm` (x0) / `flow` (10 Euler steps) / `regression`."""
    if policy.head == "ddpm":
        return f"`ddpm` ({PREDICTION_NAMES[policy.prediction]} prediction)"
    if policy.head == "flow":
        return f"`flow` ({policy.flow_steps} Euler steps)"
    return f"`regression` ({policy.regression_loss.upper()})"


def _target_text(label: str, rate: float, visual: float) -> str:
    if label not in TARGETS:
        return ""
    kind, value = TARGETS[label]
    if kind == ">=":
        return f">= {value:.0f}%: {'met' if rate >= value else 'MISSED'}"
    ratio = rate / visual if visual > 0 else float("nan")
    ok = ratio >= value if kind.startswith(">=") else ratio <= value
    return f"{kind.replace('x visual', '')}{value:.2f} x visual: {'met' if ok else 'MISSED'}"


def _markdown(cfg: QuickstartConfig, report: dict, gap: dict) -> str:
    ev = report["eval"]
    visual = ev["visual"]["mean_pc_success"]
    protocol = "any step, episodes end once decided" if cfg.eval_early_stop else "any step and last step"
    total = report["seconds"]["total"] / 60
    machine = report.get("machine") or {}
    speed = (f" on {machine['cpu']} ({machine['cores']} cores, fp32 matmul {machine['fp32_matmul_gflops']:.0f} GFLOP/s "
             f"at the start{', native bf16' if machine.get('native_bf16') else ', no native bf16'}"
             f"{'; pretraining in ' + machine['pretrain_precision'] if 'pretrain_precision' in machine else ''})"
             if machine else "")
    lines = ["# robomutual quickstart report", "",
             f"Policy trained on **visual goals only** ({cfg.policy_steps} steps, profile `{cfg.policy.profile}`, "
             f"action head {head_name(cfg.policy)}), evaluated on the `ambiguous` suite, {cfg.eval_episodes} episodes "
             f"per task and condition, {cfg.eval_max_steps} steps, execution `{cfg.eval_execution}`, success at "
             f"{protocol}. Total time {total:.1f} min{speed} (target <= {TIME_TARGET_MIN:.0f} min on a first run: "
             f"{'met' if total <= TIME_TARGET_MIN else 'MISSED'}; a second run reuses the data).", "",
             "## Success (mean over tasks, 95% Wilson interval over episodes)", "",
             "| prompt | success | 95% interval | episodes | vs visual | target |", "|---|---|---|---|---|---|"]
    for label, e in ev.items():
        a = e["success_any"]
        ratio = e["mean_pc_success"] / visual if visual > 0 else float("nan")
        lines.append(f"| {label} | {e['mean_pc_success']:.1f}% | {a['ci95_low']:.1f}-{a['ci95_high']:.1f}% | {a['n']} | "
                     f"{ratio:.2f} | {_target_text(label, e['mean_pc_success'], visual)} |")
    wrong = ev.get("wrong (visual)", {}).get("prompt_task_success_any")
    if wrong:
        lines += ["", f"The wrong control scores an episode of task A prompted with its sibling B only if A succeeded "
                      f"and B never did; in {wrong['pc_success']:.1f}% of its episodes ({wrong['ci95_low']:.1f}-"
                      f"{wrong['ci95_high']:.1f}%) the policy did B, the task its (wrong) prompt asked for."]
    if not cfg.eval_early_stop:
        lines += ["", "Success at the last step: " + ", ".join(
            f"{k} {e['success_last']['pc_success']:.1f}%" for k, e in ev.items() if e.get("success_last"))]
    gain = report.get("prompt_gain") or {}
    if gain:
        lines += ["", "## What the prompt buys (95% paired bootstrap over episodes)", "",
                  "| statistic | value | 95% interval | target |", "|---|---|---|---|"]
        est, low, high = gain["visual_minus_blind"]
        lines.append(f"| visual minus blind (points) | {est:+.1f} | {low:+.1f} to {high:+.1f} | >= "
                     f"{VISUAL_MINUS_BLIND_TARGET:.0f}: {'met' if est >= VISUAL_MINUS_BLIND_TARGET else 'MISSED'} |")
        for label in CROSS_MODAL:
            if f"kept_{label}" in gain:
                est, low, high = gain[f"kept_{label}"]
                shown = (f"{est:.2f} | {low:.2f} to {high:.2f}" if high == high
                         else "undefined | (visual minus blind is not above 0)")
                target = (f">= {KEPT_TARGET:.1f}: {'met' if est >= KEPT_TARGET else 'MISSED'}" if est == est
                          else f">= {KEPT_TARGET:.1f}")
                lines.append(f"| kept fraction, {label}: ({label} - blind) / (visual - blind) | {shown} | {target} |")
    worst = min(ev["visual"]["per_task"].items(), key=lambda kv: kv[1])
    lines += ["", f"Lowest task with visual prompts: {worst[0]} {worst[1]:.0f}% (target: every task >= "
                  f"{TASK_TARGET:.0f}%: {'met' if worst[1] >= TASK_TARGET else 'MISSED'})."]
    tasks = sorted(ev["visual"]["per_task"])
    lines += ["", "## Per task (success at any step, %)", "", "| task | " + " | ".join(ev) + " |",
              "|---|" + "---|" * len(ev)]
    for task in tasks:
        lines.append(f"| {task} | " + " | ".join(f"{ev[c]['per_task'].get(task, float('nan')):.0f}" for c in ev) + " |")
    lines += ["", "![success](success.png)"]
    if not cfg.eval_early_stop:
        lines.append("![success at the last step](success_last_step.png)")
    checks = report["encoder_checks"]
    lines += ["", "## Encoder checks on the held-out prompt demos", "",
              f"{checks['num_prompt_demos']} held-out demos of {checks['num_tasks']} tasks (chance top-1 "
              f"{checks['chance_top1']:.2f}; within a family 0.50); collapse `{checks['collapse']}` with the "
              "statistics fitted on the corpus.", "",
              "| retrieval | raw | collapsed | target |", "|---|---|---|---|"]
    for name in ("visual_to_text_top1", "visual_to_text_family_top1", "visual_to_visual_family_top1",
                 "canonical_text_to_visual_top1", "heldout_paraphrase_to_visual_top1"):
        if f"raw/{name}" not in checks:
            continue
        target = next((f">= {v:.2f} ({k.split('/')[0]}): {'met' if checks[k] >= v else 'MISSED'}"
                       for k, v in ENCODER_TARGETS.items() if k.endswith(name)), "")
        lines.append(f"| {name.replace('_top1', '').replace('_', ' ')} | {checks[f'raw/{name}']:.3f} | "
                     f"{checks[f'collapsed/{name}']:.3f} | {target} |")
    per_task = checks.get("collapsed/visual_to_visual_family_top1_per_task") or {}
    if per_task:
        lines += ["", "Visual -> visual within the family, per task (collapsed; a task whose held-out goals look like "
                      "its sibling's cannot be prompted by them): " + ", ".join(
                          f"{task} {value:.2f}" for task, value in sorted(per_task.items(), key=lambda kv: kv[1])) + "."]
    check = report.get("goal_check")
    if check:
        null = f", null goal {check['goal_check/null']:.4f}" if "goal_check/null" in check else ""
        lines += ["", f"Goal check at step {check['step']} (the action head's loss on early frames): own goal "
                      f"{check['goal_check/own']:.4f}, sibling's goal {check['goal_check/sibling']:.4f}{null}; "
                      f"gap {check['goal_check/gap']:.4f} (a policy that ignores its goal has none)."]
    lines += ["", "## Encoder and modality gap (training demos)", "",
              f"Encoder `{gap['encoder']['architecture']}` pretrained {cfg.pretrain_steps} steps on "
              f"{report['corpus']['demos']} corpus demos; retrieval over {gap['num_tasks']} tasks "
              f"(chance {1 / max(1, gap['num_tasks']):.2f}):", "",
              "| collapse | visual->text top-1 | text->visual top-1 | matched cosine | margin |", "|---|---|---|---|---|"]
    for collapse, m in gap["by_collapse"].items():
        r, c = m["retrieval"], m["matched_cosine"]
        lines.append(f"| {collapse} | {r['visual_to_text']['top1']:.3f} | {r['text_to_visual']['top1']:.3f} | "
                     f"{c['matched_mean']:.3f} | {c.get('margin', float('nan')):.3f} |")
    lines += [""] + [f"![{k}](gap/{v})" for k, v in gap["figures"].items()]
    lines += ["", "## Time (seconds)", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.0f} |" for k, v in report["seconds"].items()]
    return "\n".join(lines) + "\n"
