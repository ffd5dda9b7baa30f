"""How far a text prompt lands from its own task's visual goals, and from its family sibling's, in a grid's space.

    python benchmarks/sibling_margins.py results/builtin_cpu outputs/experiment/builtin_cpu

For each grid folder (or archive of one): the suite's embedding cache and the broad encoder's corpus statistics,
after the policy's collapse (centralize) and L2 normalisation. Per task: the mean cosine of its canonical
instruction with its own training demos' visual goals and with its sibling's (the other task of its family,
same scene and start), their difference (the margin a visual-trained policy has to tell the two apart when
prompted with text), and the share of its own visual goals nearer to its instruction than to the sibling's
(what a text-trained policy needs when prompted with visual goals). Also the cosine of a training goal after
the cosine-noise corruption with its clean self: the ball the policy learns to answer within.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.envs.tasks import families
from robomutual.gap.reducer import GapConfig, GapReducer
from robomutual.gap.stats import GapStats


def sibling_margins(grid_dir: Path, suite: str = "ambiguous") -> None:
    if not (grid_dir / "shared").is_dir():
        raise SystemExit(f"{grid_dir} has no shared/ stages (git keeps an archive's text only): restore them, e.g. "
                         "`git restore --source=1434202 results/builtin_cpu/shared`, or point at a grid folder")
    emb = EmbeddingSet.load(grid_dir / "shared" / suite / "embeddings_broad.safetensors")
    reducer = GapReducer(GapConfig(), GapStats.load(grid_dir / "shared/encoders/broad/gap_stats_corpus.safetensors",
                                                    expected_encoder=emb.encoder))
    reducer.eval()  # clean goals: no noise
    visual, text = reducer(emb.visual, "visual"), reducer(emb.text, "text")
    reducer.train()
    noisy = reducer(emb.visual, "visual", generator=torch.Generator().manual_seed(0))
    print(f"{grid_dir}: cos(corrupted goal, clean goal) {float((noisy * visual).sum(-1).mean()):.3f} "
          f"(cosine noise, alpha {reducer.config.alpha})")
    canonical = {emb.task_names[int(emb.text_task[i])]: text[i]
                 for i in range(len(emb.instructions)) if emb.text_is_canonical[i]}
    sibling = {a.name: b.name for fam in families(suite).values() for a in fam for b in fam
               if a.name != b.name and b.name in emb.task_names}
    if not sibling or not any(emb.text_is_canonical):
        raise SystemExit(f"{grid_dir}: no task of {suite!r} has a sibling in the cache, or the cache marks no "
                         "canonical instruction: this check needs a suite of two-task families (ambiguous)")
    print("| task | text -> own goals | text -> sibling's goals | margin | own goals nearer own text |\n"
          "|---|---|---|---|---|")
    margins = []
    for index, name in enumerate(emb.task_names):
        if name not in sibling:
            continue
        own = visual[emb.visual_task == index]
        other = visual[emb.visual_task == emb.task_names.index(sibling[name])]
        to_own, to_sibling = float((own @ canonical[name]).mean()), float((other @ canonical[name]).mean())
        nearer = float(((own @ canonical[name]) > (own @ canonical[sibling[name]])).float().mean())
        margins.append(to_own - to_sibling)
        print(f"| {name} | {to_own:.3f} | {to_sibling:.3f} | {to_own - to_sibling:+.3f} | {nearer:.2f} |")
    print(f"mean margin {sum(margins) / len(margins):+.3f}\n")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("grid_dirs", type=Path, nargs="+")
    p.add_argument("--suite", default="ambiguous")
    args = p.parse_args()
    for grid_dir in args.grid_dirs:
        sibling_margins(grid_dir, args.suite)


if __name__ == "__main__":
    main()
