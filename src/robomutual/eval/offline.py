"""``robomutual eval --offline=true``: judge a policy on held-out demos, without a simulator (real-robot data).

    robomutual eval --offline=true --policy=<train run>/checkpoints/last --prompt_dataset=<held-out demos>

For frames of the held-out demos (at most ``offline_frames`` per task, drawn at random over the task's demos, and
separately the first ``offline_early_frames`` steps, where the tasks of one scene start alike), in both prompt
modalities (a demo's own visual goal, its task's instruction):

- the action head's loss (denoising, or the regression head's L1 / MSE) with the demo's own goal, its SIBLING task's goal (the task whose first frames look most
  alike, as in the training-time goal check) and the learned null goal ("no prompt"), same noise for all three;
- the action error of sampled chunks against the demo's own next actions (mean absolute error per action entry,
  in the dataset's units) with each of the three goals.

A policy that reads its prompt has ``sibling`` and ``null`` above ``own`` in both; a text row near the visual row
says the prompt survives the change of modality. Writes ``offline_eval.json``, ``offline_eval.md`` and
``offline_eval.png`` (per task, the loss with each goal) into the run folder.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.data.keys import DataKeys
from robomutual.errors import IncompatibleError, InputError
from robomutual.eval.prompt_keys import prompt_keys
from robomutual.eval.prompt_overlap import check_prompts_held_out
from robomutual.policy.data import ChunkDataset
from robomutual.policy.goal_check import sibling_demos, sibling_tasks

GOALS = ("own", "sibling", "null")
MODALITIES = ("visual", "text")


def frame_sample(data: ChunkDataset, per_task: int, early: int | None, seed: int) -> torch.Tensor:
    """Up to ``per_task`` frame rows per task: all steps, or only steps < ``early``; drawn without replacement."""
    rng = np.random.default_rng(seed)
    steps = data.frame_step.numpy()
    demo_task = np.asarray(data.demo_task)[data.frame_demo.numpy()]
    rows = []
    for task in sorted(set(data.demo_task)):
        pool = np.flatnonzero((demo_task == task) & ((steps < early) if early is not None else True))
        rows.append(np.sort(rng.choice(pool, size=min(per_task, pool.size), replace=False)))
    return torch.from_numpy(np.concatenate(rows))


def _goal_sets(model, data: ChunkDataset, rows: torch.Tensor, modality: str, rng: np.random.Generator,
               siblings: dict[str, str] | None) -> dict[str, torch.Tensor]:
    """Reduced goal vectors per row: the demo's own, a demo of its sibling task's, the null goal."""
    demos = data.frame_demo[rows]
    device = model.pixel_mean.device
    out = {"own": model.goal_vectors(data.goal_embeddings(demos, modality).to(device), modality)}
    if siblings is not None:
        other = torch.tensor(sibling_demos(data, siblings, demos.tolist(), rng))
        out["sibling"] = model.goal_vectors(data.goal_embeddings(other, modality).to(device), modality)
    if model.null_goal is not None:
        out["null"] = model.blind_goal(len(rows))
    return out


@torch.no_grad()
def judge(model, data: ChunkDataset, rows: torch.Tensor, seed: int, batch: int = 128,
          sampler: str | None = None) -> dict[str, dict]:
    """Per modality, goal and task: the action head's mean loss and mean absolute action error of sampled chunks."""
    siblings = sibling_tasks(data) if len(set(data.demo_task)) > 1 else None
    tasks = [data.demo_task[d] for d in data.frame_demo[rows].tolist()]
    out: dict[str, dict] = {}
    device = model.pixel_mean.device
    for modality in MODALITIES:
        goals = _goal_sets(model, data, rows, modality, np.random.default_rng(seed), siblings)
        # the frames are read once per modality, then judged with each goal
        slices = [(start, {k: v.to(device) for k, v in data.batch(rows[start:start + batch], modality).items()})
                  for start in range(0, len(rows), batch)]
        per_goal = {}
        for name, goal in goals.items():
            losses, errors = [], []
            for start, b in slices:
                g = goal[start:start + batch].to(device)
                # the same noise for every goal (seeded per slice): differences come from the goal alone
                losses.append(model.per_sample_loss(b, torch.Generator().manual_seed(seed + start), goal=g).cpu())
                chunks = model.sample_chunk(b["agent"], b.get("wrist"), b["state"], g, sampler=sampler,
                                            generator=torch.Generator().manual_seed(seed + start))
                errors.append((chunks - b["actions"]).abs().mean(dim=(1, 2)).cpu())
            loss, error = torch.cat(losses), torch.cat(errors)
            per_goal[name] = {task: {"loss": float(loss[[t == task for t in tasks]].mean()),
                                     "action_mae": float(error[[t == task for t in tasks]].mean())}
                              for task in sorted(set(tasks))}
            per_goal[name]["all"] = {"loss": float(loss.mean()), "action_mae": float(error.mean())}
        out[modality] = per_goal
    if siblings is not None:
        out["siblings"] = siblings
    return out


def offline_evaluate(cfg, run_dir: Path) -> dict:
    """The offline report of ``cfg`` (an EvalConfig with offline=True) into ``run_dir``."""
    from robomutual.embed import embed_dataset
    from robomutual.encoders.identity import EncoderIdentity
    from robomutual.encoders.multimodal import MultimodalEncoder
    from robomutual.policy.checkpoint import load_policy
    from robomutual.runtime import resolve_device

    model, meta = load_policy(cfg.policy)
    model.to(resolve_device(cfg.device))
    encoder_dir = cfg.encoder_dir or meta.get("encoder_dir")
    if not encoder_dir:
        raise InputError(f"{cfg.policy} records no encoder folder; pass --encoder_dir (the encoder it trained with)")
    encoder = MultimodalEncoder.load(encoder_dir).eval()
    if encoder.identity != EncoderIdentity.from_dict(meta["encoder"]):
        raise IncompatibleError(f"the encoder in {encoder_dir} is not the one the policy {cfg.policy} trained with "
                                f"({meta['encoder']}); pass that encoder's folder as --encoder_dir")
    keys: DataKeys = prompt_keys(cfg)
    embeddings: EmbeddingSet = embed_dataset(encoder, cfg.prompt_dataset, paraphrases=False, keys=keys)
    # judged on training demos, own / sibling / null would measure memory, not what the prompt buys
    check_prompts_held_out(cfg.policy, dict(zip(embeddings.visual_episode, embeddings.visual_fingerprint,
                                                strict=True)), refuse=True, why="an offline judgement of held-out "
                           "prompts")
    # images, not cached features: sampling chunks needs them (a frozen tower recomputes its features from them)
    data = ChunkDataset.load(cfg.prompt_dataset, embeddings, model.cfg.chunk, model.cfg.image_size, keys)
    report = {"frames_per_task": cfg.offline_frames, "early_frames": cfg.offline_early_frames,
              "all_steps": judge(model, data, frame_sample(data, cfg.offline_frames, None, cfg.seed), cfg.seed,
                                 sampler=cfg.sampler),
              "early_steps": judge(model, data, frame_sample(data, cfg.offline_frames, cfg.offline_early_frames,
                                                             cfg.seed), cfg.seed, sampler=cfg.sampler)}
    (run_dir / "offline_eval.json").write_text(json.dumps(report, indent=2) + "\n")
    (run_dir / "offline_eval.md").write_text(markdown(report, cfg))
    plot(report, run_dir / "offline_eval.png")
    return report


def markdown(report: dict, cfg) -> str:
    lines = ["# Offline evaluation", "", f"Policy `{cfg.policy}` on the held-out demos `{cfg.prompt_dataset}`: the "
             "action head's loss and the mean absolute action error of sampled chunks with the demo's own goal, its "
             "sibling task's goal and the null goal (lower is better; a policy that reads its prompt has `own` "
             "below the other two)."]
    for part, title in (("all_steps", f"every step (up to {report['frames_per_task']} frames per task)"),
                        ("early_steps", f"the first {report['early_frames']} steps")):
        result = report[part]
        lines += ["", f"## Frames from {title}", "",
                  "| prompt | task | loss own | sibling | null | action error own | sibling | null |",
                  "|---|---|---|---|---|---|---|---|"]
        for modality in MODALITIES:
            tasks = list(result[modality]["own"])
            for task in tasks:
                cell = [result[modality].get(g, {}).get(task) for g in GOALS]
                loss = " | ".join(f"{c['loss']:.4f}" if c else "" for c in cell)
                mae = " | ".join(f"{c['action_mae']:.4f}" if c else "" for c in cell)
                lines.append(f"| {modality} | {task} | {loss} | {mae} |")
    return "\n".join(lines) + "\n"


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    result = report["all_steps"]
    tasks = [t for t in result["visual"]["own"] if t != "all"]
    fig, axes = plt.subplots(1, 2, figsize=(max(6.0, 0.9 * len(tasks) + 2), 3.6), sharey=True)
    width = 0.8 / len(GOALS)
    for ax, modality in zip(axes, MODALITIES, strict=True):
        for i, goal in enumerate(GOALS):
            if goal not in result[modality]:
                continue
            ax.bar(np.arange(len(tasks)) + (i - 1) * width, [result[modality][goal][t]["loss"] for t in tasks],
                   width, label=goal)
        ax.set_xticks(np.arange(len(tasks)), tasks, rotation=60, ha="right", fontsize=7)
        ax.set_title(f"{modality} prompts")
    axes[0].set_ylabel("action head's loss (held-out demos)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
