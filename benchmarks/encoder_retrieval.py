"""Cross-modal retrieval of held-out demos for a pretrained, a narrow and an untrained encoder.

    python benchmarks/encoder_retrieval.py --steps 1500            # after `robomutual quickstart` made the data

For each encoder and suite: the visual goal of every held-out demo (policy camera, never seen in pretraining)
retrieves its instruction among the suite's canonical instructions (V->T), and each instruction retrieves its
task among the suites' visual-goal prototypes (T->V), before and after centralize. Centralize statistics are
fitted on the even-numbered demos; retrieval is measured on the odd-numbered ones.

Encoders: `pretrained` (DecisionNCE-T with DecisionNCE's own settings on the whole corpus: 48 MT50 tasks,
several cameras, training texts; benchmarks/encoder_recipe.py measures the quickstart's recipe), `narrow` (same recipe on 8 corpus tasks that are in neither evaluated suite, the paper's
EPIC-only analogue), `untrained` (random visual tower). Prints a table and a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from robomutual.data.episodes import episode_files
from robomutual.embed import embed_dataset
from robomutual.encoders import EncoderConfig, MultimodalEncoder
from robomutual.envs.demos import make_jobs, run_jobs
from robomutual.gap import GapStats, centralize, retrieval_accuracy
from robomutual.pretrain.train import PretrainConfig, pretrain
from robomutual.runtime import configure_threads

NARROW_TASKS = ("button-press", "coffee-button", "dial-turn", "hammer", "lever-pull", "plate-slide", "sweep",
                "basketball")


def ensure_suite_data(suite: str, root: Path, demos: int, size: int) -> Path:
    folder = root / f"{suite}_{size}px"
    run_jobs(make_jobs(suite, folder, demos, 0, size, None, 2.0), workers=2)  # skips finished files
    return folder


def split_metrics(encoder: MultimodalEncoder, folder: Path) -> dict[str, object]:
    emb = embed_dataset(encoder, folder, paraphrases=False)
    demo_index = torch.tensor([int(name.rsplit("_", 1)[1]) for name in emb.visual_episode])
    fit, held = demo_index % 2 == 0, demo_index % 2 == 1
    stats = GapStats.fit(emb.visual[fit], emb.text, encoder=emb.encoder)
    out: dict[str, object] = {"tasks": len(emb.task_names), "held_out_demos": int(held.sum())}
    for name, (vis, txt) in {
        "raw": (emb.visual[held], emb.text),
        "centralize": (centralize(emb.visual[held], stats.visual_mean), centralize(emb.text, stats.text_mean)),
    }.items():
        out[name] = retrieval_accuracy(vis, txt, emb.visual_task[held], emb.text_task)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--corpus", type=Path, default=Path("data/corpus_mt50_policycam_96px"))
    p.add_argument("--data_root", type=Path, default=Path("data"))
    p.add_argument("--suites", nargs="+", default=["ambiguous", "mt10"])
    p.add_argument("--eval_demos", type=int, default=20)
    p.add_argument("--image_size", type=int, default=96, help="size of the evaluated demos")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch_size", type=int, default=64)
    p.add_argument("--visual", default="resnet18")
    p.add_argument("--encoder_size", type=int, default=64)
    p.add_argument("--bf16", action="store_true")
    p.add_argument("--out", type=Path, default=Path("outputs/benchmarks/encoder_retrieval"))
    p.add_argument("--reuse", action="store_true", help="reuse encoders already pretrained under --out")
    args = p.parse_args()
    configure_threads(2)
    folders = {s: ensure_suite_data(s, args.data_root, args.eval_demos, args.image_size) for s in args.suites}
    enc_cfg = EncoderConfig(visual=args.visual, image_size=args.encoder_size)
    narrow_files = [str(f) for f in episode_files(args.corpus) if f.name.removesuffix("_demo.hdf5") in NARROW_TASKS]
    encoders: dict[str, MultimodalEncoder] = {}
    timing: dict[str, float] = {}
    for name, datasets in {"pretrained": [str(args.corpus)], "narrow": narrow_files}.items():
        run = args.out / name
        if not (args.reuse and (run / "encoder" / "config.json").is_file()):
            start = time.perf_counter()
            pretrain(PretrainConfig(datasets=datasets, encoder=enc_cfg, steps=args.steps, batch_size=args.batch_size,
                                    bf16=args.bf16, channels_last=args.bf16, output_dir=run, name=name, threads=2,
                                    preload=True, num_workers=0, recipe="decisionnce"))  # its rows: DecisionNCE's settings
            timing[name] = time.perf_counter() - start
        encoders[name] = MultimodalEncoder.load(run / "encoder")
    torch.manual_seed(0)
    encoders["untrained"] = MultimodalEncoder(enc_cfg)

    results = {"pretrain_seconds": timing, "steps": args.steps, "batch_size": args.batch_size,
               "encoder": enc_cfg.architecture, "suites": {}}
    print(f"\n{'suite':<10} {'encoder':<11} {'collapse':<11} {'V->T top1':>9} {'V->T top5':>9} {'T->V top1':>9}")
    for suite, folder in folders.items():
        results["suites"][suite] = {}
        for name, encoder in encoders.items():
            m = split_metrics(encoder, folder)
            results["suites"][suite][name] = m
            for collapse in ("raw", "centralize"):
                r = m[collapse]
                print(f"{suite:<10} {name:<11} {collapse:<11} {r['visual_to_text']['top1']:>9.3f} "
                      f"{r['visual_to_text']['top5']:>9.3f} {r['text_to_visual']['top1']:>9.3f}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps({k: v for k, v in results.items() if k != "suites"}, indent=2))


if __name__ == "__main__":
    main()
