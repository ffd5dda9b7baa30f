"""Cross-modal transfer of the quickstart's policy, both directions, with and without prompt projection (issue 28).

    robomutual quickstart                      # once: data/ambiguous_96px, its prompt demos and the corpus
    python benchmarks/encoder_recipe.py --name base400 --extra '{"recipe": "scratch"}'   # the quickstart's encoder
    python benchmarks/prompt_projection.py --encoder outputs/benchmarks/encoder_recipe/base400/encoder \\
        --seeds 0 --episodes 20 --head ddpm                # the tables of 2026-12-20 (the epsilon head)

For each seed, trains the quickstart's policy (its profile, budget, EMA and early-frame sampling:
``quickstart.policy_train_config``) on visual goals and on text, with gap statistics fitted on the corpus, then
evaluates each in the quickstart's protocol (held-out prompt demos, 120 steps, receding, early stop) with:

- the policy's own modality, the blind control (its null goal), and the other modality as it is (the paper's
  method: collapse, no projection);
- the other modality projected into the policy's training goals (``--projection.mode=bank``: DeCap's softmax mix
  over cross-modal cosines) and, for the text-trained policy, ``paired`` (over the training demos' visual goals);
- for the visual-trained policy, the held-out paraphrases as they are and projected.

First, offline (``margins.md``): for the training paraphrases (on which the default temperature was chosen) and
the held-out prompts (the canonical instructions, the held-out paraphrases, the held-out prompt demos' goals), the margin of the goal vector the policy would see over the sibling task: its
cosine with its own task's mean training goal minus its cosine with the sibling's, as it is and projected, at
several temperatures. Then it prints and writes (``results.md``, ``results.json``) each condition's success and the kept fraction
(cross - blind) / (same - blind) with a 95% paired bootstrap interval over episodes (within each task; with several
seeds the episodes of all seeds are pooled per task). Trained policies and finished evaluations are reused.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.embed import embed_dataset
from robomutual.encoders.multimodal import MultimodalEncoder
from robomutual.envs.benchmark_data import BenchmarkData
from robomutual.envs.tasks import suite_tasks
from robomutual.eval.metrics import kept_fraction, paired_bootstrap
from robomutual.eval.prompts import other_task_in_family
from robomutual.eval.run import evaluate
from robomutual.gap.ops import l2_normalize, memory_projection
from robomutual.gap.reducer import GapReducer
from robomutual.gap.report import fit_stats
from robomutual.gap.stats import GapStats
from robomutual.policy.train import train
from robomutual.prompt_projection import ProjectionConfig
from robomutual.quickstart import QuickstartConfig, policy_eval_config, policy_train_config, quickstart_policy
from robomutual.runtime import configure_threads

# label -> (prompt, control, projection mode) per training modality; the first is the policy's own modality
CONDITIONS = {
    "visual": {"visual": ("visual", "matched", "none"), "blind": ("visual", "blind", "none"),
               "text": ("text", "matched", "none"), "text, bank": ("text", "matched", "bank"),
               "paraphrase": ("paraphrase", "matched", "none"),
               "paraphrase, bank": ("paraphrase", "matched", "bank")},
    "text": {"text": ("text", "matched", "none"), "blind": ("text", "blind", "none"),
             "visual": ("visual", "matched", "none"), "visual, bank": ("visual", "matched", "bank"),
             "visual, paired": ("visual", "matched", "paired")},
}


def evaluate_condition(qs: QuickstartConfig, data: BenchmarkData, checkpoint: Path, folder: Path, prompt: str,
                       control: str, mode: str, episodes: int, temperature: float | str) -> dict:
    info_path = folder / "eval_info.json"
    if not info_path.is_file():
        evaluate(policy_eval_config(qs, checkpoint, data.prompts, prompt, control, folder,
                                    ProjectionConfig(mode, temperature), episodes=episodes, videos_per_task=0))
    return json.loads(info_path.read_text())


def outcomes(info: dict, seed: int) -> dict[tuple[str, int], bool]:
    # episodes of several seeds pooled per task: the episode number carries the seed
    return {(e["task"], seed * 100_000 + e["episode"]): bool(e["success_any"]) for e in info["per_episode"]}


def kept_cell(conditions: dict[str, dict], cross: str, same: str, out: dict, name: str) -> str:
    """(cross - blind) / (same - blind) with its paired bootstrap interval, stored in ``out[name]``."""
    est, low, high = paired_bootstrap({k: conditions[k] for k in (cross, same, "blind")},
                                      kept_fraction(cross, same, "blind"))
    out[name] = [est, low, high]
    return f"{est:.2f} ({low:.2f} to {high:.2f})"


def _sibling_margins(goals: torch.Tensor, tasks: torch.Tensor, prototypes: torch.Tensor,
                     sibling: dict[int, int]) -> torch.Tensor:
    """cos(goal, own task's mean training goal) - cos(goal, the sibling task's)."""
    siblings = torch.tensor([sibling[int(t)] for t in tasks])
    return (goals * prototypes[tasks]).sum(-1) - (goals * prototypes[siblings]).sum(-1)


@torch.no_grad()
def offline_margins(encoder: MultimodalEncoder, shared: Path, data: BenchmarkData,
                    temperatures: tuple[float, ...] = (0.002, 0.005, 0.01, 0.02, 0.05)) -> str:
    """The margins table (see the module docstring) with the policy's collapse (corpus statistics, centralize)."""
    train_set = EmbeddingSet.load(shared / "embeddings.safetensors")
    reducer = GapReducer(QuickstartConfig().gap, GapStats.load(shared / "gap_stats_corpus.safetensors"))
    prompts = embed_dataset(encoder, data.prompts, paraphrases=False)
    specs = {s.name: s for s in suite_tasks("ambiguous")}
    names = train_set.task_names
    sibling = {i: names.index(other_task_in_family(specs[n], list(specs.values()), 0)) for i, n in enumerate(names)}

    def reduce(x: torch.Tensor, modality: str) -> torch.Tensor:
        return l2_normalize(reducer.collapse(x.float(), modality))

    goals, goal_task = reduce(train_set.visual, "visual"), train_set.visual_task
    canonical_row = {int(train_set.text_task[i]): i for i in range(len(train_set.instructions))
                     if train_set.text_is_canonical[i]}
    texts = reduce(train_set.text[[canonical_row[i] for i in range(len(names))]], "text")
    text_task = torch.arange(len(names))
    # the training paraphrases (in the embedding file, never evaluated): the signal the default temperature is
    # chosen on, so that no evaluation prompt chooses it
    trained = [i for i in range(len(train_set.instructions)) if not train_set.text_is_canonical[i]]
    train_paraphrases, train_paraphrase_task = reduce(train_set.text[trained], "text"), train_set.text_task[trained]
    held = [(names.index(n), p) for n in names for p in specs[n].eval_paraphrases]
    paraphrases = reduce(encoder.encode_text([p for _, p in held]), "text")
    paraphrase_task = torch.tensor([i for i, _ in held])
    visual_prompts = reduce(prompts.visual, "visual")
    visual_prompt_task = torch.tensor([names.index(prompts.task_names[int(t)]) for t in prompts.visual_task])
    visual_protos = l2_normalize(torch.stack([goals[goal_task == i].mean(0) for i in range(len(names))]))
    text_protos = texts  # one canonical instruction per task: its own prototype
    demo_texts = texts[goal_task]  # each training demo's instruction (the paired memory's values)
    rows = [  # (label, queries, their tasks, keys, values, prototypes of the trained modality)
        ("training paraphrases -> visual goals (bank; selects T)", train_paraphrases, train_paraphrase_task, goals,
         goals, visual_protos),
        ("canonical text -> visual goals (bank)", texts, text_task, goals, goals, visual_protos),
        ("held-out paraphrases -> visual goals (bank)", paraphrases, paraphrase_task, goals, goals, visual_protos),
        ("held-out visual goals -> instructions (bank)", visual_prompts, visual_prompt_task, demo_texts, demo_texts,
         text_protos),
        ("held-out visual goals -> instructions (paired)", visual_prompts, visual_prompt_task, goals, demo_texts,
         text_protos),
    ]
    header = " | ".join(f"T = {t:g}" for t in temperatures)
    lines = ["Margin over the sibling task (mean; share > 0 in brackets), with the policy's collapse:", "",
             f"| prompt, into | as it is | {header} |", "|---|---|" + "---|" * len(temperatures)]
    for label, queries, tasks, keys, values, protos in rows:
        raw = _sibling_margins(queries, tasks, protos, sibling)
        cells = [f"{raw.mean():.3f} ({(raw > 0).float().mean():.2f})"]
        for t in temperatures:
            m = _sibling_margins(memory_projection(queries, keys, values, t), tasks, protos, sibling)
            cells.append(f"{m.mean():.3f} ({(m > 0).float().mean():.2f})")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    own = _sibling_margins(visual_prompts, visual_prompt_task, visual_protos, sibling)
    lines += ["", f"For scale, held-out visual prompts of a visual-trained policy: {own.mean():.3f} "
                  f"({(own > 0).float().mean():.2f})."]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--encoder", type=Path, required=True, help="the quickstart's pretrained encoder folder")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task and condition")
    p.add_argument("--temperature", default=ProjectionConfig().temperature,
                   help="a number, or auto (chosen on each policy's training demos: goal_bank.choose_temperature)")
    p.add_argument("--modalities", nargs="+", default=["visual", "text"], choices=list(CONDITIONS))
    p.add_argument("--offline_only", action="store_true", help="the margins table only, no training or rollouts")
    p.add_argument("--head", default=None, choices=["ddpm", "flow", "regression"],
                   help="the policy's action head with the quickstart's defaults for it (default: the quickstart's "
                        "own; the tables of 2026-12-20 were measured with ddpm, epsilon prediction)")
    p.add_argument("--data_root", type=Path, default=Path("data"))
    p.add_argument("--out", type=Path, default=Path("outputs/benchmarks/prompt_projection"))
    args = p.parse_args()
    threads = configure_threads(2)
    data = BenchmarkData.at(args.data_root, "ambiguous", QuickstartConfig().image_size)
    shared = args.out
    shared.mkdir(parents=True, exist_ok=True)
    encoder = MultimodalEncoder.load(args.encoder)
    if not (shared / "embeddings.safetensors").is_file():
        # the statistics from the corpus (the paper's D_O), never from evaluation prompts, as the quickstart
        fit_stats(embed_dataset(encoder, data.corpus)).save(shared / "gap_stats_corpus.safetensors")
        embed_dataset(encoder, data.demos).save(shared / "embeddings.safetensors")
    margins = offline_margins(encoder, shared, data)
    (shared / "margins.md").write_text(margins + "\n")
    print(margins, flush=True)
    if args.offline_only:
        return
    pooled: dict[str, dict[str, dict]] = {m: {label: {} for label in CONDITIONS[m]} for m in args.modalities}
    rates: dict[str, dict[str, list[float]]] = {m: {label: [] for label in CONDITIONS[m]} for m in args.modalities}
    for seed in args.seeds:
        policy = quickstart_policy(**({"head": args.head} if args.head else {}))
        qs = QuickstartConfig(seed=seed, threads=threads, policy=policy)
        for modality in args.modalities:
            # the epsilon head's runs keep the folders they had before heads existed
            head = "" if (policy.head, policy.prediction) == ("ddpm", "epsilon") else f"{policy.head}_"
            run = shared / f"{head}seed{seed}" / modality
            checkpoint = run / "train" / "checkpoints" / "last"
            if not checkpoint.is_dir():
                train(policy_train_config(qs, data.demos, shared / "embeddings.safetensors", args.encoder,
                                          shared / "gap_stats_corpus.safetensors", run / "train", threads,
                                          modality=modality))
            for label, (prompt, control, mode) in CONDITIONS[modality].items():
                folder = run / "eval" / f"{label.replace(', ', '_')}_t{args.temperature}" if mode != "none" else (
                    run / "eval" / label)
                info = evaluate_condition(qs, data, checkpoint, folder, prompt, control, mode, args.episodes,
                                          args.temperature)
                pooled[modality][label].update(outcomes(info, seed))
                rates[modality][label].append(info["aggregated"]["pc_success"])
    report = {"seeds": args.seeds, "episodes_per_task": args.episodes, "temperature": args.temperature,
              "encoder": str(args.encoder), "policies": {}}
    lines = [f"Seeds {args.seeds}, {args.episodes} episodes per task and condition, projection temperature "
             f"{args.temperature}.", ""]
    for modality in args.modalities:
        conditions = pooled[modality]
        same = next(iter(CONDITIONS[modality]))
        per = {"success": {label: rates[modality][label] for label in conditions}, "kept": {}}
        lines += [f"Trained on {modality}:", "", "| prompt | success (mean over seeds) | kept fraction (95% CI) | "
                  "paraphrase: kept of the canonical text's gain (95% CI) |", "|---|---|---|---|"]
        for label in conditions:
            mean = sum(rates[modality][label]) / len(rates[modality][label])
            kept = of_text = ""
            if label not in (same, "blind"):
                kept = kept_cell(conditions, label, same, per["kept"], label)
            if label.startswith("paraphrase"):  # against the canonical text of the same projection
                of_text = kept_cell(conditions, label, label.replace("paraphrase", "text"), per["kept"],
                                    f"{label} of text")
            lines.append(f"| {label} | {mean:.1f}% | {kept} | {of_text} |")
        lines.append("")
        report["policies"][modality] = per
    (shared / "results.json").write_text(json.dumps(report, indent=2) + "\n")
    (shared / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
