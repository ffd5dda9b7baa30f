"""Bar plot of success per task and prompt condition, with Wilson error bars."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def plot_success(results: dict[str, dict], path: str | Path, protocol: str = "success_any") -> Path:
    """``results``: condition label -> eval_info dict; one bar group per task, one bar per condition."""
    labels = list(results)
    tasks = sorted({t for info in results.values() for t in info["per_task"]})
    width = 0.8 / max(1, len(labels))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(tasks) + 2), 4.2))
    x = np.arange(len(tasks) + 1)
    for i, label in enumerate(labels):
        per_task = results[label]["per_task"]
        stats = [per_task[t][protocol] if t in per_task else None for t in tasks] + [results[label]["aggregated"][protocol]]
        values = [s["pc_success"] if s else np.nan for s in stats]
        low = [s["pc_success"] - s["ci95_low"] if s else 0 for s in stats]
        high = [s["ci95_high"] - s["pc_success"] if s else 0 for s in stats]
        ax.bar(x + (i - (len(labels) - 1) / 2) * width, values, width, yerr=[low, high], capsize=2, label=label)
    ax.set_xticks(x, [*tasks, "mean"], rotation=40, ha="right", fontsize=8)
    ax.set_ylabel(f"success % ({protocol.replace('_', ' ')})")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8, ncols=min(len(labels), 5), loc="upper center", bbox_to_anchor=(0.5, 1.16))
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
