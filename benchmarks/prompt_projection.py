"""Cross-modal transfer of the quickstart's policy, both directions, with and without prompt projection (issue 28).

    robomutual quickstart                      # once: data/ambiguous_96px, its prompt demos and the corpus
    python benchmarks/encoder_recipe.py --name base400 --extra '{"recipe": "scratch"}'   # the quickstart's encoder
    python benchmarks/prompt_projection.py --encoder outputs/benchmarks/encoder_recipe/base400/encoder \\
        --seeds 0 --episodes 20

For each seed, trains the quickstart's policy (its profile, budget, EMA and early-frame sampling:
``quickstart.policy_train_config``) on visual goals and on text, with gap statistics fitted on the corpus, then
evaluates each in the quickstart's protocol (held-out prompt demos, 120 steps, receding, early stop) with:

- the policy's own modality, the blind control (its null goal), and the other modality as it is (the paper's
  method: collapse, no projection);
- the other modality projected into the policy's training goals (``--projection.mode=bank``: DeCap's softmax mix
  over cross-modal cosines) and, for the text-trained policy, ``paired`` (over the training demos' visual goals);
- for the visual-trained policy, the held-out paraphrases as they are and projected.

Prints and writes (``results.md``, ``results.json``) each condition's success and the kept fraction
(cross - blind) / (same - blind) with a 95% paired bootstrap interval over episodes (within each task; with several
seeds the episodes of all seeds are pooled per task). Trained policies and finished evaluations are reused.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from robomutual.embed import embed_dataset
from robomutual.encoders.multimodal import MultimodalEncoder
from robomutual.envs.benchmark_data import BenchmarkData
from robomutual.eval.metrics import kept_fraction, paired_bootstrap
from robomutual.eval.run import EvalConfig, evaluate
from robomutual.gap.report import fit_stats
from robomutual.policy.train import train
from robomutual.prompt_projection import ProjectionConfig
from robomutual.quickstart import QuickstartConfig, policy_train_config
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
                       control: str, mode: str, episodes: int, temperature: float) -> dict:
    info_path = folder / "eval_info.json"
    if not info_path.is_file():
        evaluate(EvalConfig(policy=str(checkpoint), prompt=prompt, control=control, prompt_dataset=str(data.prompts),
                            episodes=episodes, max_steps=qs.eval_max_steps, image_size=qs.image_size,
                            execution=qs.eval_execution, early_stop=qs.eval_early_stop, workers=qs.workers,
                            seed=qs.seed, videos_per_task=0, output_dir=folder,
                            projection=ProjectionConfig(mode, temperature)))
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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--encoder", type=Path, required=True, help="the quickstart's pretrained encoder folder")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task and condition")
    p.add_argument("--temperature", type=float, default=ProjectionConfig().temperature)
    p.add_argument("--modalities", nargs="+", default=["visual", "text"], choices=list(CONDITIONS))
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
    pooled: dict[str, dict[str, dict]] = {m: {label: {} for label in CONDITIONS[m]} for m in args.modalities}
    rates: dict[str, dict[str, list[float]]] = {m: {label: [] for label in CONDITIONS[m]} for m in args.modalities}
    for seed in args.seeds:
        qs = QuickstartConfig(seed=seed, threads=threads)
        for modality in args.modalities:
            run = shared / f"seed{seed}" / modality
            checkpoint = run / "train" / "checkpoints" / "last"
            if not checkpoint.is_dir():
                train(policy_train_config(qs, data.demos, shared / "embeddings.safetensors", args.encoder,
                                          shared / "gap_stats_corpus.safetensors", run / "train", threads,
                                          modality=modality))
            for label, (prompt, control, mode) in CONDITIONS[modality].items():
                folder = run / "eval" / f"{label.replace(', ', '_')}_t{args.temperature:g}" if mode != "none" else (
                    run / "eval" / label)
                info = evaluate_condition(qs, data, checkpoint, folder, prompt, control, mode, args.episodes,
                                          args.temperature)
                pooled[modality][label].update(outcomes(info, seed))
                rates[modality][label].append(info["aggregated"]["pc_success"])
    report = {"seeds": args.seeds, "episodes_per_task": args.episodes, "temperature": args.temperature,
              "encoder": str(args.encoder), "policies": {}}
    lines = [f"Seeds {args.seeds}, {args.episodes} episodes per task and condition, projection temperature "
             f"{args.temperature:g}.", ""]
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
