"""Pretraining throughput and the cached-embedding speed-up, measured in one process.

    python benchmarks/pretrain_speed.py --visual resnet18 --size 64 --batch 64

1. DecisionNCE training steps (frame pairs/s) of the visual tower: fp32, then bf16 autocast + channels_last.
2. Goal embeddings for one policy batch: re-encoding the first and last frame of every sample with the
   encoder (what the official code does every step, at the encoder's input size) vs gathering rows of the
   embedding cache. The ratio is the speed-up of `robomutual embed`.
Run on a quiet machine; prints JSON.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from robomutual.distributed import DistInfo
from robomutual.encoders import EncoderConfig, MultimodalEncoder
from robomutual.pretrain.train import contrastive_loss


def time_steps(encoder, frames, text, bf16: bool, steps: int) -> float:
    tower = encoder.visual_tower
    if bf16:
        tower.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(tower.parameters(), lr=1e-4, fused=True)
    for i in range(steps + 2):
        if i == 2:
            start = time.perf_counter()
        loss = contrastive_loss(tower, encoder, frames, text, DistInfo(), bf16=bf16, channels_last=bf16)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return frames.shape[0] * steps / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--visual", default="resnet18")
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    encoder = MultimodalEncoder(EncoderConfig(visual=args.visual, image_size=args.size))
    frames = torch.rand(args.batch, 2, 3, args.size, args.size)
    text = torch.randn(args.batch, encoder.dim)
    fp32 = time_steps(encoder, frames, text, bf16=False, steps=args.steps)
    bf16 = time_steps(encoder, frames, text, bf16=True, steps=args.steps)

    encoder.eval()
    firsts = torch.randint(0, 256, (args.batch, 96, 96, 3), dtype=torch.uint8)
    lasts = torch.randint(0, 256, (args.batch, 96, 96, 3), dtype=torch.uint8)
    cache = torch.randn(5000, encoder.dim)
    index = torch.randint(0, 5000, (args.batch,))
    with torch.no_grad():
        encoder.encode_visual_goal(firsts, lasts)
        start = time.perf_counter()
        for _ in range(args.steps):
            encoder.encode_visual_goal(firsts, lasts)
        encode_s = (time.perf_counter() - start) / args.steps
        start = time.perf_counter()
        for _ in range(1000):
            cache.index_select(0, index)
        cached_s = (time.perf_counter() - start) / 1000
    print(json.dumps({
        "encoder": encoder.config.architecture, "batch": args.batch, "threads": args.threads,
        "pretrain_pairs_per_s": {"fp32": fp32, "bf16_channels_last": bf16, "ratio": bf16 / fp32},
        "goal_embeddings_per_batch_s": {"re_encode": encode_s, "cache": cached_s, "speedup": encode_s / cached_s},
    }, indent=2))


if __name__ == "__main__":
    main()
