"""Encoder recipes compared on the quickstart's data: pretrain on the corpus, retrieval on held-out prompt demos.

    robomutual quickstart                      # once, for data/ambiguous_96px, its prompts and the corpus
    python benchmarks/encoder_recipe.py --name e3 --steps 400 \\
        --extra '{"mask_same_instruction": true, "learn_logit_scale": true, "logit_scale": 14.3, "endpoint_prob": 1.0}'

Pretrains resnet18 @ 64 (batch 64, bf16 where the CPU computes it natively else fp32, as the quickstart; its
mild augmentation, plus the PretrainConfig fields in --extra) on the corpus, then measures on the 100 held-out prompt demos (policy camera; never in the corpus or
the training demos): visual->text top-1 (10-way, canonical instructions), visual->visual within the family
(2-way, against the training goals' prototypes), and the canonical instructions / held-out paraphrases
retrieving their task among the training goals, raw and after centralize with statistics fitted on the corpus
(`corpus/*`) or on the suite's training embeddings (`suite/*`): the quickstart's encoder checks
(robomutual.eval.encoder_checks.prompt_retrieval), computed by the same code. One JSON line per run is appended to --results.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from robomutual.embed import embed_dataset
from robomutual.encoders import EncoderConfig, MultimodalEncoder
from robomutual.envs.tasks import suite_tasks
from robomutual.eval.encoder_checks import prompt_retrieval
from robomutual.gap.reducer import GapConfig, GapReducer
from robomutual.gap.report import fit_stats
from robomutual.pretrain.train import PretrainConfig, pretrain
from robomutual.runtime import configure_threads, native_bf16


def metrics(encoder: MultimodalEncoder, train, prompts, corpus) -> dict[str, float]:
    """The quickstart's encoder checks (eval.encoder_checks), with statistics from the corpus and from the suite."""
    specs = list(suite_tasks("ambiguous"))
    out: dict[str, float] = {}
    for name, stats in {"corpus": fit_stats(corpus), "suite": fit_stats(train)}.items():
        checks = prompt_retrieval(encoder, train, prompts, GapReducer(GapConfig(), stats), specs)
        out.update({f"{name}/{k}": v for k, v in checks.items() if k.startswith("collapsed/")})
        out.update({k: v for k, v in checks.items() if k.startswith("raw/")})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--name", required=True)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--extra", default="{}", help="JSON of further PretrainConfig fields")
    p.add_argument("--data_root", type=Path, default=Path("data"))
    p.add_argument("--out", type=Path, default=Path("outputs/benchmarks/encoder_recipe"))
    p.add_argument("--results", type=Path, default=Path("outputs/benchmarks/encoder_recipe/results.jsonl"))
    p.add_argument("--encoder", type=Path, default=None,
                   help="measure this pretrained encoder folder (e.g. a grid's shared/encoders/broad/encoder) "
                        "instead of pretraining one; its steps are read from its config.json, --extra is only recorded")
    args = p.parse_args()
    configure_threads(2)
    corpus = args.data_root / "corpus_mt50_policycam_96px"
    run = args.out / args.name
    start = time.perf_counter()
    if args.encoder is None:
        cfg = dict(datasets=[str(corpus)], encoder=EncoderConfig(visual="resnet18", image_size=64),
                   steps=args.steps, batch_size=64, output_dir=run, bf16=native_bf16(), channels_last=True,
                   preload=True, num_workers=0, brightness=0.0, crop_scale_min=0.8, threads=2, progress=False,
                   recipe="decisionnce")  # the rows' base: DecisionNCE's loss settings + the mild augmentation
        pretrain(PretrainConfig(**{**cfg, **json.loads(args.extra)}))
    seconds = time.perf_counter() - start
    folder = run / "encoder" if args.encoder is None else args.encoder
    encoder = MultimodalEncoder.load(folder)
    m = metrics(encoder, embed_dataset(encoder, args.data_root / "ambiguous_96px"),
                embed_dataset(encoder, args.data_root / "ambiguous_prompts_96px", paraphrases=False),
                embed_dataset(encoder, corpus))
    # a measured encoder's own step count, from its pretraining config (--steps is then only a label)
    config_file = folder.parent / "config.json"
    steps = args.steps if args.encoder is None else (
        json.loads(config_file.read_text())["config"]["steps"] if config_file.is_file() else None)
    history_file = folder.parent / "history.jsonl"
    if history_file.is_file():
        history = [json.loads(line) for line in history_file.read_text().splitlines()]
        m["final_loss"] = sum(h["loss"] for h in history[-5:]) / len(history[-5:])
    if args.encoder is None:
        m["pretrain_s"] = round(seconds)
    print(args.name, json.dumps({k: round(v, 3) for k, v in m.items() if isinstance(v, float)}))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    with args.results.open("a") as f:
        f.write(json.dumps({"name": args.name, "steps": steps, "extra": json.loads(args.extra),
                            "encoder": str(folder), **m}) + "\n")


if __name__ == "__main__":
    main()
