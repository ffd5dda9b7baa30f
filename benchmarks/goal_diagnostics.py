"""Which tasks a trained policy can be prompted for, offline: goal separability and goal reliance per task.

    python benchmarks/goal_diagnostics.py --policy <train run>/checkpoints/last \\
        --embeddings <the policy's embedding file> [--data_root data]

1. Separability of the prompts themselves: the mean cosine of the policy's reduced visual goals (collapse +
   normalise, no noise) between two training demos of one task ("within") and between demos of the task and of
   its sibling ("across"; siblings found from the data as in the goal check). A family whose "across" is as high as
   its "within" cannot be told apart by its visual goals, whatever the policy does with them.
2. Reliance on the goal on HELD-OUT demos (the prompt demos: initial states training never saw): the goal check's
   denoising losses on early frames (steps < 8) per task, with the demo's own goal, another demo's goal of the
   task, the sibling's goal and the learned null goal. ``sibling`` well above ``own`` means the policy acts on
   the goal; ``null`` near ``own`` means it acts the same without one.
3. Cross-modal reliance on the same held-out frames: the goal check with the canonical instructions as goals
   (``own`` = the task's, ``sibling`` = the sibling's, through the text collapse) beside the visual one. The ratio
   of the text gap to the visual gap (sibling - own) is the offline signal of the kept fraction: it ranked the convnet
   and the frozen policy as their rollouts did (docs/ladder.md).

Prints one table per part; no rollouts, a minute or two on a CPU.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.embed import embed_dataset
from robomutual.encoders import MultimodalEncoder
from robomutual.policy.checkpoint import load_policy, meta_keys
from robomutual.policy.data import ChunkDataset
from robomutual.policy.goal_check import GoalCheck, sibling_tasks
from robomutual.policy.train import cache_frozen_features
from robomutual.runtime import configure_threads


def separability(model, data: ChunkDataset) -> dict[str, dict[str, float]]:
    """Per task: mean cosine of reduced visual goals within the task and across to its sibling's demos."""
    goals = model.goal_vectors(data.goal_embeddings(torch.arange(len(data.demo_task)), "visual"), "visual")
    tasks = data.demo_task
    out = {}
    for task, sibling in sibling_tasks(data).items():
        own = goals[[t == task for t in tasks]]
        other = goals[[t == sibling for t in tasks]]
        pairs = own @ own.T
        n = len(own)
        within = float((pairs.sum() - pairs.diagonal().sum()) / max(1, n * (n - 1)))  # distinct demos only
        out[task] = {"sibling": sibling, "within": within, "across": float((own @ other.T).mean())}
    return out


@torch.no_grad()
def reliance(model, data: ChunkDataset, samples: int, seed: int) -> dict[str, dict[str, float]]:
    """Per task: mean goal-check losses (own / task / sibling / null) over ``samples`` early frames."""
    check = GoalCheck(data, "visual", samples=samples, seed=seed)
    batch = data.batch(check.indices, "visual")
    tasks = [data.demo_task[d] for d in data.frame_demo[check.indices].tolist()]
    goals = {"own": model.goal_vectors(batch["goal"], "visual"), "task": model.goal_vectors(check.task_goal, "visual"),
             "sibling": model.goal_vectors(check.sibling_goal, "visual"), "null": model.blind_goal(len(tasks))}
    losses = {name: model.per_sample_loss(batch, torch.Generator().manual_seed(seed), goal=goal)
              for name, goal in goals.items()}
    return {task: {name: float(loss[torch.tensor([t == task for t in tasks])].mean()) for name, loss in losses.items()}
            for task in sorted(set(tasks))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", type=Path, required=True, help="a policy checkpoint folder (trained on visual goals)")
    p.add_argument("--embeddings", type=Path, required=True, help="the embedding file the policy trained on")
    p.add_argument("--encoder", type=Path, help="default: the encoder folder the policy records")
    p.add_argument("--data_root", type=Path, default=Path("data"))
    p.add_argument("--suite", default="ambiguous")
    p.add_argument("--samples", type=int, default=800, help="held-out early frames in the reliance check")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    configure_threads(2)
    model, meta = load_policy(args.policy)
    encoder = MultimodalEncoder.load(args.encoder or meta["encoder_dir"]).eval()
    size, chunk = model.cfg.image_size, model.cfg.chunk
    keys = meta_keys(args.policy)  # the data read as the policy's training read it
    train = ChunkDataset.load(args.data_root / f"{args.suite}_96px", EmbeddingSet.load(args.embeddings), chunk, size,
                              keys)
    prompts_dir = args.data_root / f"{args.suite}_prompts_96px"
    heldout = ChunkDataset.load(prompts_dir, embed_dataset(encoder, prompts_dir, paraphrases=False, keys=keys), chunk,
                                size, keys)
    if model.tower is not None:
        cache_frozen_features(model, heldout, fit_standardization=False, progress=False)
    sep, rel = separability(model, train), reliance(model, heldout, args.samples, args.seed)
    checks = {modality: {k.split("/")[1]: v for k, v in GoalCheck(heldout, modality, samples=args.samples,
                                                                  seed=args.seed)(model).items()}
              for modality in ("visual", "text")}
    print("| task | sibling | goal cosine within | across | held-out loss own | task | sibling | null |")
    print("|---|---|---|---|---|---|---|---|")
    for task in sorted(sep):
        s, r = sep[task], rel.get(task, {})
        print(f"| {task} | {s['sibling']} | {s['within']:.3f} | {s['across']:.3f} | "
              + " | ".join(f"{r[k]:.3f}" if k in r else "" for k in ("own", "task", "sibling", "null")) + " |")
    print()
    print("| held-out goals | own | sibling | null | gap (sibling - own) |")
    print("|---|---|---|---|---|")
    for modality, c in checks.items():
        print(f"| {modality} | {c['own']:.3f} | {c['sibling']:.3f} | {c.get('null', float('nan')):.3f} | {c['gap']:.3f} |")
    ratio = checks["text"]["gap"] / checks["visual"]["gap"] if checks["visual"]["gap"] > 0 else float("nan")
    print(f"text gap / visual gap: {ratio:.2f}")
    print(json.dumps({"separability": sep, "reliance": rel, "goal_checks": checks, "text_over_visual_gap": ratio}))


if __name__ == "__main__":
    main()
