"""Peak memory and speed of policy training with its frames in memory vs on disk, at 1x and 4x the data.

    robomutual quickstart                      # once, for data/ambiguous_96px
    python benchmarks/streaming_data.py [--steps 40]

Builds a 4x copy of the quickstart's training demos (symbolic links under new names, so every demo is a distinct
episode), embeds both with a small random encoder (the goals' values do not matter for memory or speed), then runs
`robomutual train` (the quickstart's `cpu` policy, batch 64, 8 noise draws) in a fresh process per case, with
`--frame_store=memory` and `--frame_store=disk`, and reports each process's peak resident memory (its ru_maxrss)
and training samples/s (the mean of history.jsonl after the first logged interval). Prints one JSON line per case
and the two ratios the issue asks for: disk's RSS growth from 1x to 4x, and disk's samples/s over memory's at 1x.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import torch


def make_copies(source: Path, out: Path, copies: int) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    for i in range(copies):
        for f in sorted(source.glob("*.hdf5")):
            link = out / f"copy{i}_{f.name}"
            if not link.exists():
                link.symlink_to(f.resolve())
    return out


def embed(folder: Path, encoder_dir: Path, out: Path) -> Path:
    from robomutual.embed import embed_dataset
    from robomutual.encoders import MultimodalEncoder

    if not out.is_file():
        embed_dataset(MultimodalEncoder.load(encoder_dir).eval(), folder).save(out)
    return out


def run_case(dataset: Path, embeddings: Path, store: str, steps: int, out: Path) -> dict:
    cmd = [sys.executable, "-m", "robomutual.cli", "train", f"--dataset={dataset}", f"--embeddings={embeddings}",
           "--policy.profile=cpu", "--policy.noise_samples=8", f"--steps={steps}", "--batch_size=64",
           "--warmup_steps=5", "--log_every=5", "--goal_check_every=0", f"--save_every={steps}", "--threads=2",
           f"--frame_store={store}", "--progress=false", f"--output_dir={out}"]
    out.mkdir(parents=True, exist_ok=True)
    with (out / "stderr.log").open("w") as err:  # a file, not a pipe: a full pipe would block the child
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"train failed ({store}, {dataset}): {(out / 'stderr.log').read_text()[-2000:]}")
    history = [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]
    speeds = [h["samples_per_s"] for h in history[1:] if "samples_per_s" in h]
    return {"peak_rss_mb": round(usage.ru_maxrss / 1024), "samples_per_s": round(sum(speeds) / len(speeds), 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data_root", type=Path, default=Path("data"))
    p.add_argument("--out", type=Path, default=Path("outputs/benchmarks/streaming_data"))
    p.add_argument("--steps", type=int, default=40)
    args = p.parse_args()
    from robomutual.encoders import EncoderConfig, MultimodalEncoder

    torch.manual_seed(0)
    encoder_dir = args.out / "encoder"
    if not (encoder_dir / "config.json").is_file():
        MultimodalEncoder(EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)).save(encoder_dir)
    sizes = {"1x": make_copies(args.data_root / "ambiguous_96px", args.out / "data_1x", 1),
             "4x": make_copies(args.data_root / "ambiguous_96px", args.out / "data_4x", 4)}
    results = {}
    for size, folder in sizes.items():
        emb = embed(folder, encoder_dir, args.out / f"embeddings_{size}.safetensors")
        for store in ("memory", "disk"):
            results[(store, size)] = run_case(folder, emb, store, args.steps, args.out / f"run_{store}_{size}")
            print(json.dumps({"frame_store": store, "data": size, **results[(store, size)]}), flush=True)
    growth = results[("disk", "4x")]["peak_rss_mb"] / results[("disk", "1x")]["peak_rss_mb"] - 1
    memory_growth = results[("memory", "4x")]["peak_rss_mb"] / results[("memory", "1x")]["peak_rss_mb"] - 1
    speed = results[("disk", "1x")]["samples_per_s"] / results[("memory", "1x")]["samples_per_s"]
    print(json.dumps({"disk_rss_growth_1x_to_4x": round(growth, 3), "memory_rss_growth_1x_to_4x": round(memory_growth, 3),
                      "disk_over_memory_samples_per_s_1x": round(speed, 3)}))


if __name__ == "__main__":
    main()
