"""``robomutual quickstart``: the whole method end to end on the built-in benchmark, offline.

1. scripted-expert demos of the ``ambiguous`` suite (training data), a held-out set for visual prompts and
   the out-of-domain encoder corpus (MT50 tasks, other cameras, paraphrased instructions);
2. DecisionNCE-T pretraining of the visual tower on the corpus;
3. the embedding cache of the training demos and their instructions, the gap statistics and their figures;
4. the policy, trained on VISUAL goals only;
5. evaluation with visual prompts, text prompts, unseen paraphrases, and the wrong / blind controls;
6. report.md with the results table and the figures.

``--tiny=true`` runs the same path at toy size (2 tasks, a few steps) in well under a minute.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from robomutual.embed import embed_dataset
from robomutual.encoders.multimodal import EncoderConfig, MultimodalEncoder
from robomutual.envs.benchmark_data import BenchmarkData, prepare
from robomutual.eval.plots import plot_success
from robomutual.eval.run import EvalConfig, evaluate
from robomutual.gap.reducer import GapConfig
from robomutual.gap.report import fit_stats, write_report
from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.train import TrainConfig, train
from robomutual.pretrain.train import PretrainConfig, pretrain
from robomutual.runs import RunConfig, make_run_dir
from robomutual.runtime import configure_threads

CONDITIONS = {  # label -> (prompt kind, control, output folder)
    "visual": ("visual", "matched", "visual"),
    "text": ("text", "matched", "text"),
    "paraphrase": ("paraphrase", "matched", "paraphrase"),
    "wrong (visual)": ("visual", "wrong", "wrong_visual"),
    "blind": ("visual", "blind", "blind"),
}


@dataclass
class QuickstartConfig(RunConfig):
    name: str = "quickstart"
    # Toy sizes (2 tasks, 2 demos, 32 px, a few steps) to check the whole path quickly.
    tiny: bool = False
    num_demos: int = 50
    prompt_demos: int = 5
    corpus_demos: int = 8
    image_size: int = 96
    workers: int = 2
    encoder: EncoderConfig = field(default_factory=lambda: EncoderConfig(visual="resnet18", image_size=64))
    pretrain_steps: int = 600
    pretrain_batch: int = 64
    # Milder augmentation than DecisionNCE's (brightness 0.5, crop scale 0.2-1): from random init on this
    # machine, those settings left held-in retrieval at 37% top-1 after 300 steps, these at 74%.
    pretrain_brightness: float = 0.0
    pretrain_crop_scale_min: float = 0.8
    gap: GapConfig = field(default_factory=GapConfig)
    policy: PolicyConfig = field(default_factory=lambda: PolicyConfig(profile="cpu"))
    policy_steps: int = 1000
    policy_batch: int = 64
    eval_episodes: int = 4
    eval_max_steps: int = 150
    # receding horizon acts on a whole chunk per prediction: 6x fewer policy calls than temporal ensembling
    eval_execution: str = "receding"
    # Datasets are kept here between runs, so a second quickstart resumes instead of regenerating.
    data_root: Path = Path("data")

    def __post_init__(self) -> None:
        if self.tiny:
            self.num_demos, self.prompt_demos, self.corpus_demos, self.image_size = 2, 1, 2, 32
            self.encoder = EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)
            self.pretrain_steps, self.pretrain_batch = 3, 4
            self.gap = GapConfig(delete_k=16)
            self.policy = PolicyConfig(profile="custom", image_size=32, chunk=4, mlp_width=64, mlp_blocks=1,
                                       diffusion_steps=5, ddim_steps=3, time_dim=32, bf16=False, channels_last=False)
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
    report: dict[str, object] = {"seconds": {}}
    seconds = report["seconds"]

    t = _stage(1, f"demos of the ambiguous suite -> {data.demos}, held-out prompt demos -> {data.prompts}, "
                  f"out-of-domain encoder corpus -> {data.corpus}")
    report.update(prepare(data, "ambiguous", cfg.num_demos, cfg.prompt_demos, cfg.corpus_demos, cfg.image_size,
                          cfg.seed, cfg.workers, run_dir, tasks=tasks,
                          corpus_tasks=["drawer-open", "reach"] if cfg.tiny else None))
    seconds["data"] = time.perf_counter() - t

    t = _stage(2, f"DecisionNCE pretraining, {cfg.pretrain_steps} steps")
    pretrain_dir = pretrain(PretrainConfig(datasets=[str(corpus_dir)], encoder=cfg.encoder, steps=cfg.pretrain_steps,
                                           batch_size=cfg.pretrain_batch, output_dir=run_dir / "pretrain",
                                           bf16=not cfg.tiny, channels_last=not cfg.tiny, threads=threads,
                                           seed=cfg.seed, preload=True, num_workers=0,
                                           brightness=cfg.pretrain_brightness,
                                           crop_scale_min=cfg.pretrain_crop_scale_min))
    seconds["pretrain"] = time.perf_counter() - t

    t = _stage(3, "embedding cache, gap statistics, retrieval and figures")
    encoder_dir = pretrain_dir / "encoder"
    embeddings = embed_dataset(MultimodalEncoder.load(encoder_dir), demos_dir)
    embeddings_path = embeddings.save(run_dir / "embeddings.safetensors")
    gap = write_report(embeddings, fit_stats(embeddings), cfg.gap, run_dir / "gap", seed=cfg.seed)
    report["retrieval"] = {c: m["retrieval"] for c, m in gap["by_collapse"].items()}
    seconds["embed_gap"] = time.perf_counter() - t

    t = _stage(4, f"policy on VISUAL goals only, {cfg.policy_steps} steps")
    cfg.policy.train_modality, cfg.policy.gap = "visual", cfg.gap
    train_dir = train(TrainConfig(dataset=str(demos_dir), embeddings=str(embeddings_path), encoder_dir=str(encoder_dir),
                                  policy=cfg.policy, steps=cfg.policy_steps, batch_size=cfg.policy_batch,
                                  warmup_steps=min(500, cfg.policy_steps // 10), save_every=cfg.policy_steps,
                                  output_dir=run_dir / "train", threads=threads, seed=cfg.seed))
    seconds["train"] = time.perf_counter() - t

    t = _stage(5, "evaluation: " + ", ".join(CONDITIONS))
    results = {}
    for label, (prompt, control, folder_name) in CONDITIONS.items():
        folder = evaluate(EvalConfig(policy=str(train_dir / "checkpoints" / "last"), tasks=tasks, prompt=prompt,
                                     control=control, prompt_dataset=str(prompts_dir), episodes=cfg.eval_episodes,
                                     max_steps=cfg.eval_max_steps, image_size=size, execution=cfg.eval_execution,
                                     workers=cfg.workers, seed=cfg.seed,
                                     output_dir=run_dir / "eval" / folder_name))
        results[label] = json.loads((folder / "eval_info.json").read_text())
    plot_success(results, run_dir / "success.png")
    plot_success(results, run_dir / "success_last_step.png", protocol="success_last")
    report["eval"] = {label: {"mean_pc_success": info["aggregated"]["pc_success"],
                              "success_any": info["aggregated"]["success_any"],
                              "success_last": info["aggregated"].get("success_last"),
                              "per_task": {k: v["success_any"]["pc_success"] for k, v in info["per_task"].items()}}
                      for label, info in results.items()}
    seconds["eval"] = time.perf_counter() - t
    seconds["total"] = time.perf_counter() - started
    _stage(6, "report")
    (run_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (run_dir / "report.md").write_text(_markdown(cfg, report, gap))
    print(f"[quickstart] done in {seconds['total'] / 60:.1f} min: {run_dir / 'report.md'}")
    return run_dir


def _markdown(cfg: QuickstartConfig, report: dict, gap: dict) -> str:
    ev = report["eval"]
    visual = ev["visual"]["mean_pc_success"]
    lines = ["# robomutual quickstart report", "",
             f"Policy trained on **visual goals only** ({cfg.policy_steps} steps, profile `{cfg.policy.profile}`), "
             f"evaluated on the `ambiguous` suite, {cfg.eval_episodes} episodes per task and condition, "
             f"{cfg.eval_max_steps} steps, execution `{cfg.eval_execution}`. Total time "
             f"{report['seconds']['total'] / 60:.1f} min.", "",
             "## Success (mean over tasks)", "",
             "| prompt | success at any step | success at last step | vs visual |", "|---|---|---|---|"]
    for label, e in ev.items():
        last = e["success_last"]["pc_success"] if e["success_last"] else float("nan")
        ratio = e["mean_pc_success"] / visual if visual > 0 else float("nan")
        lines.append(f"| {label} | {e['mean_pc_success']:.1f}% | {last:.1f}% | {ratio:.2f} |")
    tasks = sorted(ev["visual"]["per_task"])
    lines += ["", "## Per task (success at any step, %)", "", "| task | " + " | ".join(ev) + " |",
              "|---|" + "---|" * len(ev)]
    for task in tasks:
        lines.append(f"| {task} | " + " | ".join(f"{ev[c]['per_task'].get(task, float('nan')):.0f}" for c in ev) + " |")
    lines += ["", "![success](success.png)", "![success at the last step](success_last_step.png)", "",
              "## Encoder and modality gap", "",
              f"Encoder `{gap['encoder']['architecture']}` pretrained {cfg.pretrain_steps} steps on "
              f"{report['corpus']['demos']} out-of-domain demos; retrieval over {gap['num_tasks']} tasks "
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
