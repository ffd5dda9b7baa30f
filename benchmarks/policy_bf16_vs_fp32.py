"""Does bf16 autocast + channels_last training track fp32? Same seed, same batches, both precisions.

    python benchmarks/policy_bf16_vs_fp32.py --dataset data/ambiguous_96px --embeddings E --steps 300

Prints the loss of each precision averaged over windows of 25 steps, their ratio, and the speed of each.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.policy.augment import augment
from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.data import ChunkDataset
from robomutual.policy.train import TrainConfig, build_policy


def run(data: ChunkDataset, bf16: bool, steps: int, batch: int) -> tuple[list[float], float]:
    torch.manual_seed(0)
    cfg = TrainConfig(dataset="-", embeddings="-", policy=PolicyConfig(profile="cpu"))
    cfg.policy.bf16, cfg.policy.channels_last = bf16, bf16
    model = build_policy(cfg, data).train()
    if bf16:
        model.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4, fused=True)
    losses, start = [], time.perf_counter()
    for step in range(steps):
        g = torch.Generator().manual_seed(step)
        b = data.batch(torch.randint(0, len(data), (batch,), generator=g), "visual", g)
        b["agent"], b["wrist"] = augment(b["agent"], "shift", g), augment(b["wrist"], "shift", g)
        loss = model.compute_loss(b, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses, steps * batch / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", default="data/ambiguous_96px")
    p.add_argument("--embeddings", required=True)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--window", type=int, default=25)
    args = p.parse_args()
    torch.set_num_threads(2)
    data = ChunkDataset.load(args.dataset, EmbeddingSet.load(args.embeddings), 6, 64)
    fp32, fp32_rate = run(data, False, args.steps, args.batch)
    bf16, bf16_rate = run(data, True, args.steps, args.batch)
    w = args.window
    windows = [{"steps": f"{i}-{i + w}", "fp32": sum(fp32[i:i + w]) / w, "bf16": sum(bf16[i:i + w]) / w}
               for i in range(0, args.steps - w + 1, w)]
    for row in windows:
        row["ratio"] = row["bf16"] / row["fp32"]
    print(json.dumps({"windows": windows, "samples_per_s": {"fp32": fp32_rate, "bf16_channels_last": bf16_rate}},
                     indent=2))


if __name__ == "__main__":
    main()
