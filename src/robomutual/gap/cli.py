"""Configs and entry points of ``robomutual gap fit`` and ``robomutual gap report``."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from robomutual.data.embeddings import EmbeddingSet
from robomutual.data.keys import DataKeys
from robomutual.errors import InputError
from robomutual.gap.figures import mean_difference_plot
from robomutual.gap.reducer import GapConfig
from robomutual.gap.report import fit_stats, write_report
from robomutual.gap.stats import GapStats
from robomutual.runs import RunConfig, make_run_dir
from robomutual.runtime import configure_threads


@dataclass
class GapFitConfig(RunConfig):
    # Embedding file written by `robomutual embed` (safetensors); or --dataset with --encoder_dir instead.
    embeddings: Path | None = None
    # Instead of --embeddings: a folder of episode files to embed first (the paper's D_O: the encoder's pretraining
    # corpus, e.g. data/corpus_mt50_policycam_96px), with the encoder of --encoder_dir. Never the evaluation prompts.
    dataset: str | None = None
    # The encoder folder (`<pretrain run>/encoder`) that embeds --dataset; the statistics record its identity.
    encoder_dir: str | None = None
    # Which camera of --dataset to read (robomutual.data.keys; unset: the defaults).
    keys: DataKeys = field(default_factory=DataKeys)
    gap: GapConfig = field(default_factory=GapConfig)


@dataclass
class GapReportConfig(RunConfig):
    # Embedding file written by `robomutual embed` (safetensors).
    embeddings: Path | None = None
    # Gap statistics from `robomutual gap fit`; default: fit them on the embedding file itself.
    stats: Path | None = None
    gap: GapConfig = field(default_factory=GapConfig)
    # t-SNE is the slowest figure (seconds per thousand points); switch it off for quick looks.
    tsne: bool = True


def _require_embeddings(path: Path | None) -> EmbeddingSet:
    if path is None:
        raise InputError("--embeddings is required: the path of an embedding file from `robomutual embed`")
    return EmbeddingSet.load(path)


def _fit_embeddings(cfg: GapFitConfig) -> EmbeddingSet:
    """The embeddings to fit on: --embeddings, or --dataset embedded by --encoder_dir's encoder (one command for the
    corpus statistics instead of `embed` then `gap fit`)."""
    if cfg.dataset is None:
        if cfg.encoder_dir is not None:
            raise InputError("--encoder_dir embeds --dataset: pass --dataset=<episode folder> too, or only --embeddings")
        return _require_embeddings(cfg.embeddings)
    if cfg.embeddings is not None or cfg.encoder_dir is None:
        raise InputError("pass either --embeddings=<file>, or --dataset=<episode folder> with --encoder_dir=<encoder "
                         f"folder> (got embeddings={cfg.embeddings}, dataset={cfg.dataset}, encoder_dir={cfg.encoder_dir})")
    from robomutual.embed import embed_dataset
    from robomutual.encoders.multimodal import MultimodalEncoder

    return embed_dataset(MultimodalEncoder.load(cfg.encoder_dir), cfg.dataset, keys=cfg.keys)


def gap_fit(cfg: GapFitConfig) -> Path:
    configure_threads(cfg.threads)
    embeddings = _fit_embeddings(cfg)
    stats = fit_stats(embeddings)
    run_dir = make_run_dir("gap fit", cfg)
    stats.save(run_dir / "gap_stats.safetensors")
    mean_difference_plot(stats, run_dir / "mean_difference.png", highlight_k=min(cfg.gap.deleted_count(stats.dim), stats.dim - 1))
    summary = {**stats.to_metadata(), "gap_norm": float(stats.gap.norm()),
               "top_gap_dims": stats.top_gap_dims(min(cfg.gap.deleted_count(stats.dim), stats.dim - 1)).tolist()}
    (run_dir / "gap_stats.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"gap statistics of {embeddings.dim}-d embeddings -> {run_dir / 'gap_stats.safetensors'}")
    return run_dir


def gap_report(cfg: GapReportConfig) -> Path:
    configure_threads(cfg.threads)
    embeddings = _require_embeddings(cfg.embeddings)
    stats = GapStats.load(cfg.stats, expected_encoder=embeddings.encoder) if cfg.stats else fit_stats(embeddings)
    run_dir = make_run_dir("gap report", cfg)
    report = write_report(embeddings, stats, cfg.gap, run_dir, tsne=cfg.tsne, seed=cfg.seed)
    print(f"{'collapse':<11} {'V->T top1':>9} {'T->V top1':>9} {'matched cos':>11} {'margin':>7}")
    for collapse, m in report["by_collapse"].items():
        r, c = m["retrieval"], m["matched_cosine"]
        print(f"{collapse:<11} {r['visual_to_text']['top1']:>9.3f} {r['text_to_visual']['top1']:>9.3f} "
              f"{c['matched_mean']:>11.3f} {c.get('margin', float('nan')):>7.3f}")
    print(f"report -> {run_dir / 'report.json'}")
    return run_dir
