"""Peak memory and speed of policy training with its frames in memory vs on disk, at 1x and 4x the data.

    robomutual quickstart                      # once, for data/ambiguous_96px
    python benchmarks/streaming_data.py [--steps 40]

Builds a 4x copy of the quickstart's training demos (symbolic links under new names, so every demo is a distinct
episode), embeds both with a small random encoder (the goals' values do not matter for memory or speed), then runs
`robomutual train` (the quickstart's `cpu` policy, batch 64, 8 noise draws) in a fresh process per case, with
`--frame_store=memory` and `--frame_store=disk`, and reports each process's peak resident memory (its VmHWM)
and training samples/s (the mean of history.jsonl after the first logged interval). Processes run one after another,
so their speeds carry the machine's drift; the speed ratio is therefore measured again in ONE process: both stores of
the 1x data loaded side by side, the same policy trained in blocks of --block steps from each, the two blocks of a
round on the same batch rows and in alternating order, timed per block. The frames are in the page cache either way
(the disk store of 4x is 2.5 GB on a 24 GB machine): data really bigger than RAM reads from the disk, not measured. Prints one JSON line per case and the ratios the issue asks for: disk's RSS
growth from 1x to 4x, and disk's samples/s over memory's (same process).
"""

from __future__ import annotations

import argparse
import json
import shutil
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


# The child reports its own peak from /proc/self/status (VmHWM: this process image's high-water mark). ru_maxrss
# from wait4 would not do: Linux carries the forking parent's resident size into the child's across exec.
CHILD = ("import pathlib, sys; from robomutual.cli import main; rc = main(sys.argv[2:]); "
         "hwm = next(line for line in open('/proc/self/status') if line.startswith('VmHWM')).split()[1]; "
         "pathlib.Path(sys.argv[1]).write_text(hwm); sys.exit(rc)")


def run_case(dataset: Path, embeddings: Path, store: str, steps: int, out: Path) -> dict:
    cmd = [sys.executable, "-c", CHILD, str(out / "peak_kb"), "train", f"--dataset={dataset}", f"--embeddings={embeddings}",
           "--policy.profile=cpu", "--policy.noise_samples=8", f"--steps={steps}", "--batch_size=64",
           "--warmup_steps=5", "--log_every=5", "--goal_check_every=0", f"--save_every={steps}", "--threads=2",
           f"--frame_store={store}", "--progress=false", f"--output_dir={out}"]
    shutil.rmtree(out, ignore_errors=True)  # history.jsonl is appended to: a rerun must not average with this one
    out.mkdir(parents=True)
    with (out / "stderr.log").open("w") as err:  # a file, not a pipe: a full pipe would block the child
        code = subprocess.call(cmd, stdout=subprocess.DEVNULL, stderr=err)
    if code != 0:
        raise SystemExit(f"train failed ({store}, {dataset}): {(out / 'stderr.log').read_text()[-2000:]}")
    history = [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]
    speeds = [h["samples_per_s"] for h in history[1:] if "samples_per_s" in h]
    peak_kb = int((out / "peak_kb").read_text())
    return {"peak_rss_mb": round(peak_kb / 1024), "samples_per_s": round(sum(speeds) / len(speeds), 1)}


def same_process_speed(dataset: Path, embeddings: Path, out: Path, rounds: int, block: int) -> dict:
    """Training samples/s from each store in one process, blocks of ``block`` steps alternating ``rounds`` times."""
    import time

    from robomutual.data.embeddings import EmbeddingSet
    from robomutual.policy.configuration import PolicyConfig
    from robomutual.policy.data import ChunkDataset
    from robomutual.policy.train import TrainConfig, build_policy
    from robomutual.runtime import configure_threads

    configure_threads(2)
    emb = EmbeddingSet.load(embeddings)
    policy = PolicyConfig(profile="cpu", noise_samples=8)
    stores = {"memory": ChunkDataset.load(dataset, emb, policy.chunk, policy.image_size),
              "disk": ChunkDataset.load(dataset, emb, policy.chunk, policy.image_size, frame_store="disk",
                                        store_dir=out / "same_process_store")}
    cfg = TrainConfig(dataset=str(dataset), embeddings=str(embeddings), policy=policy)
    torch.manual_seed(0)
    model = build_policy(cfg, stores["memory"]).train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    rng = torch.Generator().manual_seed(0)
    seconds = {name: 0.0 for name in stores}
    n = len(stores["memory"])
    for r in range(rounds + 1):  # round 0 warms up and is not counted
        rows_of_round = [torch.randint(n, (64,), generator=rng) for _ in range(block)]
        order = list(stores) if r % 2 == 0 else list(stores)[::-1]
        for name in order:
            data = stores[name]
            start = time.perf_counter()
            for rows in rows_of_round:
                loss = model.compute_loss(data.batch(rows, "visual"), torch.Generator().manual_seed(r))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
            if r > 0:
                seconds[name] += time.perf_counter() - start
    shutil.rmtree(out / "same_process_store", ignore_errors=True)
    return {name: round(rounds * block * 64 / s, 1) for name, s in seconds.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data_root", type=Path, default=Path("data"))
    p.add_argument("--out", type=Path, default=Path("outputs/benchmarks/streaming_data"))
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--rounds", type=int, default=6, help="same-process speed: alternating blocks per store")
    p.add_argument("--block", type=int, default=10, help="same-process speed: steps per block")
    p.add_argument("--speed_only", action="store_true", help="only the same-process speed ratio")
    args = p.parse_args()
    from robomutual.encoders import EncoderConfig, MultimodalEncoder

    torch.manual_seed(0)
    encoder_dir = args.out / "encoder"
    if not (encoder_dir / "config.json").is_file():
        MultimodalEncoder(EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)).save(encoder_dir)
    sizes = {"1x": make_copies(args.data_root / "ambiguous_96px", args.out / "data_1x", 1),
             "4x": make_copies(args.data_root / "ambiguous_96px", args.out / "data_4x", 4)}
    speed = same_process_speed(sizes["1x"], embed(sizes["1x"], encoder_dir, args.out / "embeddings_1x.safetensors"),
                               args.out, args.rounds, args.block)
    print(json.dumps({"same_process_samples_per_s": speed, "disk_over_memory": round(speed["disk"] / speed["memory"], 3)}),
          flush=True)
    if args.speed_only:
        return
    results = {}
    for size, folder in sizes.items():
        emb = embed(folder, encoder_dir, args.out / f"embeddings_{size}.safetensors")
        for store in ("memory", "disk"):
            results[(store, size)] = run_case(folder, emb, store, args.steps, args.out / f"run_{store}_{size}")
            print(json.dumps({"frame_store": store, "data": size, **results[(store, size)]}), flush=True)
    growth = results[("disk", "4x")]["peak_rss_mb"] / results[("disk", "1x")]["peak_rss_mb"] - 1
    memory_growth = results[("memory", "4x")]["peak_rss_mb"] / results[("memory", "1x")]["peak_rss_mb"] - 1
    separate = results[("disk", "1x")]["samples_per_s"] / results[("memory", "1x")]["samples_per_s"]
    print(json.dumps({"disk_rss_growth_1x_to_4x": round(growth, 3), "memory_rss_growth_1x_to_4x": round(memory_growth, 3),
                      "disk_over_memory_samples_per_s_same_process": round(speed["disk"] / speed["memory"], 3),
                      "disk_over_memory_samples_per_s_separate_processes_1x": round(separate, 3)}))


if __name__ == "__main__":
    main()
