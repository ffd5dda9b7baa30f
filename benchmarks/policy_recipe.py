"""Policy recipes on a given encoder: train on visual (or text) goals, log the goal check, evaluate briefly.

    python benchmarks/policy_recipe.py --name p2 --encoder outputs/benchmarks/encoder_recipe/e3/encoder \\
        --steps 3000 --episodes 3 --conditions visual:matched,text:matched,visual:wrong

Embeds the training demos with the encoder and fits the gap statistics on the corpus (both cached beside the
encoder), trains the policy (PolicyConfig fields in --policy, TrainConfig fields in --train) and prints the
goal check (denoising loss on early frames with the own / the sibling's / the null goal, see
robomutual.policy.goal_check), then evaluates each `prompt:control` condition for --episodes episodes per task
(120 steps, receding horizon, early stop). One JSON line per run is appended to --results.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from robomutual.embed import embed_dataset
from robomutual.encoders import MultimodalEncoder
from robomutual.eval.run import EvalConfig, evaluate
from robomutual.gap.reducer import GapConfig
from robomutual.gap.report import fit_stats
from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.train import TrainConfig, train
from robomutual.runtime import configure_threads


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--name", required=True)
    p.add_argument("--encoder", type=Path, required=True, help="a saved encoder folder")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--modality", default="visual", choices=["visual", "text"])
    p.add_argument("--policy", default='{"profile": "cpu"}', help="JSON of PolicyConfig fields")
    p.add_argument("--gap", default="{}", help="JSON of GapConfig fields")
    p.add_argument("--train", default='{"early_fraction": 0.25}', help="JSON of further TrainConfig fields")
    p.add_argument("--episodes", type=int, default=0, help="per task and condition (0: no evaluation)")
    p.add_argument("--conditions", default="visual:matched,visual:wrong")
    p.add_argument("--eval_seed", type=int, default=0,
                   help="evaluation seed (episodes' initial states and prompt demos): 0 is the quickstart's evaluation; "
                        "choose between recipes on another (e.g. 1000), whose episodes no reported evaluation uses")
    p.add_argument("--data_root", type=Path, default=Path("data"))
    p.add_argument("--out", type=Path, default=Path("outputs/benchmarks/policy_recipe"))
    p.add_argument("--results", type=Path, default=Path("outputs/benchmarks/policy_recipe/results.jsonl"))
    args = p.parse_args()
    configure_threads(2)
    demos, run = args.data_root / "ambiguous_96px", args.out / args.name
    cache = args.encoder.parent / "cache"
    cache.mkdir(exist_ok=True)
    if not (cache / "stats.safetensors").exists():
        encoder = MultimodalEncoder.load(args.encoder)
        embed_dataset(encoder, demos).save(cache / "emb.safetensors")
        fit_stats(embed_dataset(encoder, args.data_root / "corpus_mt50_policycam_96px")).save(cache / "stats.safetensors")
    policy = PolicyConfig(**json.loads(args.policy))
    policy.gap, policy.train_modality = GapConfig(**json.loads(args.gap)), args.modality
    start = time.perf_counter()
    cfg = dict(dataset=str(demos), embeddings=str(cache / "emb.safetensors"), encoder_dir=str(args.encoder),
               gap_stats=str(cache / "stats.safetensors"), policy=policy, steps=args.steps, batch_size=64,
               warmup_steps=min(500, args.steps // 10), save_every=args.steps, output_dir=run / "train", threads=2,
               progress=False, goal_check_every=250, log_every=50)
    train_dir = train(TrainConfig(**{**cfg, **json.loads(args.train)}))
    history = [json.loads(line) for line in (train_dir / "history.jsonl").read_text().splitlines()]
    result = {"name": args.name, "train_s": round(time.perf_counter() - start),
              "final_loss": sum(h["loss"] for h in history[-5:]) / 5,
              "goal_checks": [{k: v for k, v in h.items() if k.startswith("goal_check") or k == "step"}
                              for h in history if "goal_check/gap" in h], "args": {k: str(v) for k, v in vars(args).items()}}
    print(json.dumps(result), flush=True)
    result["eval"] = {}
    for condition in args.conditions.split(",") if args.episodes else []:
        prompt, control = condition.split(":")
        folder = evaluate(EvalConfig(policy=str(train_dir / "checkpoints" / "last"), prompt=prompt, control=control,
                                     prompt_dataset=str(args.data_root / "ambiguous_prompts_96px"),
                                     episodes=args.episodes, max_steps=120, image_size=96, execution="receding",
                                     early_stop=True, workers=2, videos_per_task=0, seed=args.eval_seed,
                                     output_dir=run / "eval" / condition.replace(":", "_")))
        info = json.loads((folder / "eval_info.json").read_text())
        agg = info["aggregated"]
        result["eval"][condition] = {
            "pc_success": agg["pc_success"], "ci95": [agg["success_any"]["ci95_low"], agg["success_any"]["ci95_high"]],
            "prompt_task_pc": (agg.get("prompt_task_success_any") or {}).get("pc_success"),
            "per_task": {k: v["success_any"]["pc_success"] for k, v in info["per_task"].items()}}
        print(condition, json.dumps(result["eval"][condition]), flush=True)
    args.results.parent.mkdir(parents=True, exist_ok=True)
    with args.results.open("a") as f:
        f.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
