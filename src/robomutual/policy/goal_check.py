"""A cheap offline signal of whether a policy uses its goal, logged while it trains.

In a family of the `ambiguous` suite both tasks start from the same pixels, so on the first frames of a demo
only the goal says which way to go. ``GoalCheck`` takes a fixed set of such early frames and compares the
action head's loss (denoising for the ddpm and flow heads, the chunk's L1 / MSE for regression) with each demo's OWN
goal against the loss with the goal of its SIBLING task (same noise and steps, where the head draws them): a policy that ignores its goal shows no gap; one that uses it has ``sibling - own`` > 0.
This is the number to tune on before spending rollouts. ``own`` is the demo's own goal, which training saw with
these very frames; ``task`` is the goal of ANOTHER demo of the same task (how a prompt arrives at evaluation),
so ``task`` well below ``sibling`` says the policy reads the task from the goal, not only the demo.

Siblings are found from the data, not from task names: for each task, the other task whose demos' mean first
agent-view frame is closest in pixels (tasks of one family start from identical frames).
"""

from __future__ import annotations

import numpy as np
import torch

from robomutual.errors import InputError
from robomutual.policy.data import ChunkDataset


def sibling_tasks(data: ChunkDataset) -> dict[str, str]:
    """Task -> the other task whose mean first frame is nearest (L2 over pixels)."""
    tasks = sorted(set(data.demo_task))
    if len(tasks) < 2:
        raise InputError("the goal check needs demos of at least two tasks")
    firsts = data.frame_step == 0
    demo_of_first = data.frame_demo[firsts].numpy()
    frames = data.agent[firsts.numpy()].astype(np.float32)
    means = np.stack([frames[[data.demo_task[d] == t for d in demo_of_first]].mean(0) for t in tasks])
    dist = ((means[:, None] - means[None]) ** 2).reshape(len(tasks), len(tasks), -1).mean(-1)
    np.fill_diagonal(dist, np.inf)
    return {t: tasks[int(dist[i].argmin())] for i, t in enumerate(tasks)}


def sibling_demos(data: ChunkDataset, siblings: dict[str, str], demos: list[int], rng: np.random.Generator
                  ) -> list[int]:
    """For each demo of ``demos``, one demo of its sibling task, drawn from ``rng`` (the goal a wrong prompt gives)."""
    demos_of = data.demos_of_task
    return [int(rng.choice(demos_of[siblings[data.demo_task[d]]])) for d in demos]


class GoalCheck:
    """Own-goal vs sibling-goal loss of the action head on ``samples`` early frames (steps < ``early_frames``)."""

    def __init__(self, data: ChunkDataset, modality: str, early_frames: int = 8, samples: int = 64,
                 seed: int = 0) -> None:
        if early_frames < 1 or samples < 1:
            raise InputError(f"early_frames={early_frames} and samples={samples} must be >= 1")
        self.data, self.seed = data, seed
        self.modality = "text" if modality == "text" else "visual"
        self.siblings = sibling_tasks(data)
        rng = np.random.default_rng(seed)
        early = torch.nonzero(data.frame_step < early_frames).flatten().numpy()
        self.indices = torch.from_numpy(np.sort(rng.choice(early, size=min(samples, early.size), replace=False)))
        own_demos = data.frame_demo[self.indices].tolist()
        self.sibling_goal = data.goal_embeddings(torch.tensor(sibling_demos(data, self.siblings, own_demos, rng)),
                                                 self.modality)
        demos_of = data.demos_of_task
        # another demo of the same task where the task has one (else the demo itself)
        same_task = [int(rng.choice([o for o in demos_of[data.demo_task[d]] if o != d] or [d])) for d in own_demos]
        self.task_goal = data.goal_embeddings(torch.tensor(same_task), self.modality)

    @torch.no_grad()
    def __call__(self, model: torch.nn.Module) -> dict[str, float]:
        was_training = model.training
        model.eval()  # no goal noise, no dropout: the goals as the policy will be prompted
        device = next(model.parameters()).device  # the check's tensors live on the CPU, the model may not
        try:
            batch = {k: v.to(device) for k, v in self.data.batch(self.indices, self.modality).items()}
            losses = {}
            kinds = {"own": batch["goal"], "task": self.task_goal, "sibling": self.sibling_goal}
            for name, raw in kinds.items():
                goal = model.goal_vectors(raw.to(device), self.modality)
                g = torch.Generator().manual_seed(self.seed)  # the same noise and steps for every goal
                losses[name] = float(model.per_sample_loss(batch, g, goal=goal).mean())
            if getattr(model, "null_goal", None) is not None:
                g = torch.Generator().manual_seed(self.seed)
                null = model.blind_goal(len(self.indices))
                losses["null"] = float(model.per_sample_loss(batch, g, goal=null).mean())
        finally:
            model.train(was_training)
        out = {f"goal_check/{k}": v for k, v in losses.items()}
        out["goal_check/gap"] = losses["sibling"] - losses["own"]
        return out
