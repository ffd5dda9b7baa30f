"""``robomutual gap fit`` / ``gap report``: statistics and diagnostics of an embedding file, as JSON and PNG."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from robomutual.data.embeddings import EmbeddingSet
from robomutual.gap.diagnostics import matched_cosine_stats, modality_gap_norm, retrieval_accuracy
from robomutual.gap.figures import cosine_heatmap, mean_difference_plot, tsne_plot
from robomutual.gap.reducer import COLLAPSES, GapConfig, GapReducer
from robomutual.gap.stats import GapStats


def fit_stats(embeddings: EmbeddingSet) -> GapStats:
    """Gap statistics of an embedding file (every visual goal and every instruction counts once)."""
    return GapStats.fit(embeddings.visual, embeddings.text, encoder=embeddings.encoder)


def collapse_metrics(embeddings: EmbeddingSet, reducer: GapReducer) -> dict[str, object]:
    """Retrieval, matched cosines and gap norm after the reducer's collapse (evaluation mode: no noise)."""
    vis = reducer.eval()(embeddings.visual, "visual")
    txt = reducer.eval()(embeddings.text, "text")
    return {
        "retrieval": retrieval_accuracy(vis, txt, embeddings.visual_task, embeddings.text_task),
        "matched_cosine": matched_cosine_stats(vis, txt, embeddings.visual_task, embeddings.text_task),
        "gap_norm": modality_gap_norm(vis, txt),
        "output_dim": reducer.output_dim,
    }


def write_report(embeddings: EmbeddingSet, stats: GapStats, config: GapConfig, out_dir: str | Path,
                 tsne: bool = True, seed: int = 0) -> dict[str, object]:
    """Metrics for every collapse method and the figures for ``config.collapse``; returns what report.json holds."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stats.check_compatible(embeddings.dim, embeddings.encoder)
    reducers = {c: GapReducer(replace(config, collapse=c), stats) for c in COLLAPSES}
    report: dict[str, object] = {
        "encoder": embeddings.encoder.to_dict(),
        "num_tasks": len(set(embeddings.visual_task.tolist())),
        "num_visual": int(embeddings.visual.shape[0]),
        "num_text": int(embeddings.text.shape[0]),
        "stats": stats.to_metadata(),
        "delete_k": config.deleted_count(stats.dim),
        "delete_fraction_of_dim": config.deleted_count(stats.dim) / stats.dim,
        "chosen_collapse": config.collapse,
        "by_collapse": {c: collapse_metrics(embeddings, r) for c, r in reducers.items()},
    }
    figures = {
        "mean_difference": mean_difference_plot(stats, out_dir / "mean_difference.png", highlight_k=config.deleted_count(stats.dim)),
        "heatmap_raw": cosine_heatmap(embeddings.visual, embeddings.text, embeddings.visual_task, embeddings.text_task,
                                      embeddings.task_names, out_dir / "heatmap_raw.png", "Before collapse (raw)"),
    }
    chosen = reducers[config.collapse]
    vis, txt = chosen(embeddings.visual, "visual"), chosen(embeddings.text, "text")
    figures["heatmap_collapsed"] = cosine_heatmap(vis, txt, embeddings.visual_task, embeddings.text_task,
                                                  embeddings.task_names, out_dir / "heatmap_collapsed.png",
                                                  f"After collapse ({config.collapse})")
    if tsne:
        figures["tsne"] = tsne_plot(
            [("before collapse", embeddings.visual, embeddings.text), (f"after {config.collapse}", vis, txt)],
            embeddings.visual_task, embeddings.text_task, out_dir / "tsne.png", seed=seed)
    report["figures"] = {k: p.name for k, p in figures.items()}
    (out_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    return report
