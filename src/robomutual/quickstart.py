"""``robomutual quickstart``: the most complete pipeline that exists so far, end to end, offline.

Today: generate the built-in benchmark (scripted-expert demos of the ``ambiguous`` suite) and the
out-of-domain encoder corpus (MT50 tasks seen from other cameras, paraphrased instructions), pretrain the
visual tower with DecisionNCE-T on the corpus, embed the benchmark's demos and instructions, fit the gap
statistics, and write report.md with retrieval before and after collapse, the cosine heatmaps and t-SNE.
Policy training and evaluation join this verb as they land. ``--tiny=true`` runs the same path at toy size.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from robomutual.embed import embed_dataset
from robomutual.encoders.multimodal import EncoderConfig, MultimodalEncoder
from robomutual.envs.demos import make_jobs, run_jobs, write_summary
from robomutual.gap.reducer import GapConfig
from robomutual.gap.report import fit_stats, write_report
from robomutual.pretrain.train import PretrainConfig, pretrain
from robomutual.runs import RunConfig, make_run_dir
from robomutual.runtime import configure_threads


@dataclass
class QuickstartConfig(RunConfig):
    name: str = "quickstart"
    # Toy sizes (2 tasks, 2 demos, 32 px, a few pretraining steps) to check the whole path quickly.
    tiny: bool = False
    num_demos: int = 50
    corpus_demos: int = 20
    image_size: int = 96
    workers: int = 2
    encoder: EncoderConfig = field(default_factory=lambda: EncoderConfig(visual="resnet18", image_size=64))
    pretrain_steps: int = 1500
    pretrain_batch: int = 64
    gap: GapConfig = field(default_factory=GapConfig)
    # Datasets are kept here between runs, so a second quickstart resumes instead of regenerating.
    data_root: Path = Path("data")

    def __post_init__(self) -> None:
        if self.tiny:
            self.num_demos, self.corpus_demos, self.image_size = 2, 2, 32
            self.encoder = EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)
            self.pretrain_steps, self.pretrain_batch = 3, 4
            self.gap = GapConfig(delete_k=16)


def _generate(jobs, workers: int, path: Path) -> dict[str, object]:
    start = time.perf_counter()
    summary = write_summary(run_jobs(jobs, workers), path, time.perf_counter() - start)
    return {"folder": str(jobs[0].path.parent), "demos": summary["total_demos"],
            "megabytes": round(summary["total_bytes"] / 1e6, 1), "wall_seconds": round(summary["wall_seconds"], 1),
            "expert_success": {k: v["expert_success"] for k, v in summary["tasks"].items()}}


def _markdown(report: dict, gap: dict) -> str:
    lines = ["# robomutual quickstart report", "",
             f"Encoder: `{gap['encoder']['architecture']}` pretrained {report['pretrain']['steps']} steps "
             f"({report['pretrain']['wall_seconds']:.0f} s) on {report['corpus']['demos']} out-of-domain demos; "
             f"evaluated on {gap['num_visual']} demos of {gap['num_tasks']} tasks of the `ambiguous` suite.", "",
             "## Cross-modal retrieval (task level)", "",
             "| collapse | visual->text top-1 | text->visual top-1 | matched cosine | margin |", "|---|---|---|---|---|"]
    for collapse, m in gap["by_collapse"].items():
        r, c = m["retrieval"], m["matched_cosine"]
        lines.append(f"| {collapse} | {r['visual_to_text']['top1']:.3f} | {r['text_to_visual']['top1']:.3f} | "
                     f"{c['matched_mean']:.3f} | {c.get('margin', float('nan')):.3f} |")
    lines += ["", f"Chance top-1: {1 / max(1, gap['num_tasks']):.3f}.", "", "## Figures", ""]
    lines += [f"![{k}](gap/{v})" for k, v in gap["figures"].items()]
    lines += ["", "## Data", "", "| dataset | demos | MB | seconds | lowest expert success |", "|---|---|---|---|---|"]
    for key in ("demos", "corpus"):
        d = report[key]
        lines.append(f"| {d['folder']} | {d['demos']} | {d['megabytes']} | {d['wall_seconds']} | "
                     f"{min(d['expert_success'].values()):.2f} |")
    return "\n".join(lines) + "\n"


def quickstart(cfg: QuickstartConfig) -> Path:
    threads = configure_threads(cfg.threads)
    run_dir = make_run_dir("quickstart", cfg)
    tasks = ["drawer-open", "drawer-close"] if cfg.tiny else None
    corpus_tasks = ["drawer-open", "reach"] if cfg.tiny else None
    demos_dir = cfg.data_root / f"ambiguous_{cfg.image_size}px"
    corpus_dir = cfg.data_root / f"corpus_mt50_{cfg.image_size}px"
    report: dict[str, object] = {}
    print(f"[quickstart 1/4] demos of the ambiguous suite -> {demos_dir}")
    report["demos"] = _generate(make_jobs("ambiguous", demos_dir, cfg.num_demos, cfg.seed, cfg.image_size, None, 2.0,
                                          tasks=tasks), cfg.workers, run_dir / "generation_demos.json")
    print(f"[quickstart 2/4] out-of-domain encoder corpus -> {corpus_dir}")
    report["corpus"] = _generate(make_jobs("mt50", corpus_dir, cfg.corpus_demos, cfg.seed, cfg.image_size, None, 2.0,
                                           tasks=corpus_tasks, corpus=True), cfg.workers, run_dir / "generation_corpus.json")
    print(f"[quickstart 3/4] DecisionNCE pretraining, {cfg.pretrain_steps} steps")
    start = time.perf_counter()
    pretrain_dir = pretrain(PretrainConfig(datasets=[str(corpus_dir)], encoder=cfg.encoder, steps=cfg.pretrain_steps,
                                           batch_size=cfg.pretrain_batch, output_dir=run_dir / "pretrain",
                                           bf16=not cfg.tiny, channels_last=not cfg.tiny,
                                           threads=threads, seed=cfg.seed, num_workers=0 if cfg.tiny else 1))
    report["pretrain"] = {"steps": cfg.pretrain_steps, "wall_seconds": time.perf_counter() - start,
                          "encoder": str(pretrain_dir / "encoder")}
    print("[quickstart 4/4] embedding cache, gap statistics, retrieval and figures")
    encoder = MultimodalEncoder.load(pretrain_dir / "encoder")
    embeddings = embed_dataset(encoder, demos_dir)
    embeddings.save(run_dir / "embeddings.safetensors")
    stats = fit_stats(embeddings)
    stats.save(run_dir / "gap_stats.safetensors")
    gap = write_report(embeddings, stats, cfg.gap, run_dir / "gap", seed=cfg.seed)
    report["gap"] = {c: m["retrieval"] for c, m in gap["by_collapse"].items()}
    (run_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (run_dir / "report.md").write_text(_markdown(report, gap))
    print(f"[quickstart] done: {run_dir / 'report.md'}")
    return run_dir
