"""Policy training throughput, chunk latency and the share of the machine's matmul rate, in one process.

    python benchmarks/policy_speed.py            # quiet machine, 2 threads

1. Training samples/s (batch 64) of the `cpu` (FiLM convnet), `cpu_resnet` (FiLM ResNet18, the previous CPU
   profile) and `paper` profiles on cached goal embeddings; the convnet's speed-up over ResNet18.
2. The same `cpu` step when goals are re-encoded by an encoder every step (the official design: first and last
   frame of every sample through the visual tower), for our resnet18@64 encoder and for CLIP RN50 @224; ratio.
3. Latency of one chunk at batch 1: DDPM (25 steps) and DDIM (10 steps).
4. FLOPs of a training step (torch.utils.flop_counter) over its time, against a bf16 / fp32 matmul's rate.
5. The `cpu` step with bf16 autocast against fp32, on this CPU (`cpu` picks bf16 only where it is native).
Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from robomutual.encoders import EncoderConfig, MultimodalEncoder
from robomutual.encoders.identity import EncoderIdentity
from robomutual.gap import GapConfig, GapReducer, GapStats
from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.modeling import RoboMutualPolicy
from robomutual.policy.normalization import MinMax
from robomutual.runtime import native_bf16

DIM = 384


def make_policy(profile: str, **fields) -> RoboMutualPolicy:
    cfg = PolicyConfig(profile=profile, **fields)
    stats = GapStats.fit(torch.randn(64, DIM), torch.randn(16, DIM), encoder=EncoderIdentity("bench", DIM, "0"))
    model = RoboMutualPolicy(cfg, GapReducer(GapConfig(), stats), MinMax(-torch.ones(4), torch.ones(4)),
                             MinMax(-torch.ones(4), torch.ones(4)))
    if cfg.channels_last:
        model.to(memory_format=torch.channels_last)
    return model.train()


def batch(model: RoboMutualPolicy, b: int) -> dict[str, torch.Tensor]:
    s = 96  # stored demo size; the policy resizes to its own
    return {"agent": torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8),
            "wrist": torch.randint(0, 256, (b, s, s, 3), dtype=torch.uint8),
            "state": torch.randn(b, 4), "actions": torch.rand(b, model.cfg.chunk, 4) * 2 - 1,
            "goal": torch.randn(b, DIM), "goal_is_text": torch.zeros(b, dtype=torch.bool)}


def train_rate(model, data, steps: int, encoder: MultimodalEncoder | None = None) -> float:
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, fused=True)
    frames = torch.randint(0, 256, (data["agent"].shape[0], 96, 96, 3), dtype=torch.uint8)
    for i in range(steps + 2):
        if i == 2:
            start = time.perf_counter()
        if encoder is not None:  # the official design: the goal comes from the encoder at every step
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                data["goal"] = encoder.encode_visual_goal(frames, frames.flip(0)).float()
        loss = model.compute_loss(data)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return data["agent"].shape[0] * steps / (time.perf_counter() - start)


def matmul_rate(dtype: torch.dtype, n: int = 2048, reps: int = 10) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    start = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - start)


def precision(steps: int) -> dict[str, object]:
    """The `cpu` profile's training step with bf16 autocast and in fp32, alternating twice (noise shows)."""
    rates: dict[str, list[float]] = {"bf16": [], "fp32": []}
    for _ in range(2):
        for name, bf16 in (("bf16", True), ("fp32", False)):
            model = make_policy("cpu", bf16=bf16)
            rates[name].append(train_rate(model, batch(model, 64), steps))
    best = {k: max(v) for k, v in rates.items()}
    return {"native_bf16": native_bf16(), "samples_per_s": rates, "bf16_over_fp32": best["bf16"] / best["fp32"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--precision_only", action="store_true", help="only part 5 (bf16 vs fp32 on this CPU)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    out: dict[str, object] = {"threads": args.threads, "batch": 64}
    if args.precision_only:
        out["cpu_profile_precision"] = precision(args.steps)
        print(json.dumps(out, indent=2))
        return
    cpu = make_policy("cpu")
    data = batch(cpu, 64)
    out["cpu_samples_per_s"] = train_rate(cpu, data, args.steps)
    resnet = make_policy("cpu_resnet")
    out["cpu_resnet_samples_per_s"] = train_rate(resnet, batch(resnet, 64), args.steps)
    out["convnet_speedup_vs_resnet18"] = out["cpu_samples_per_s"] / out["cpu_resnet_samples_per_s"]
    ours = MultimodalEncoder(EncoderConfig(visual="resnet18", image_size=64)).eval()
    out["cpu_reencode_resnet18_64_samples_per_s"] = train_rate(cpu, data, args.steps, ours)
    clip = MultimodalEncoder(EncoderConfig(visual="clip-rn50", image_size=224), text_tower=ours.text_tower).eval()
    out["cpu_reencode_clip_rn50_224_samples_per_s"] = train_rate(cpu, data, max(2, args.steps // 2), clip)
    out["cache_speedup_vs_resnet18_64"] = out["cpu_samples_per_s"] / out["cpu_reencode_resnet18_64_samples_per_s"]
    out["cache_speedup_vs_clip_rn50_224"] = out["cpu_samples_per_s"] / out["cpu_reencode_clip_rn50_224_samples_per_s"]
    paper = make_policy("paper")
    out["paper_samples_per_s"] = train_rate(paper, batch(paper, 64), max(2, args.steps // 2))

    cpu.eval()
    obs = batch(cpu, 1)
    goal = cpu.goal_vectors(obs["goal"], "visual")
    for sampler in ("ddpm", "ddim"):
        cpu.sample_chunk(obs["agent"], obs["wrist"], obs["state"], goal, sampler=sampler)
        start = time.perf_counter()
        for _ in range(10):
            cpu.sample_chunk(obs["agent"], obs["wrist"], obs["state"], goal, sampler=sampler)
        out[f"chunk_latency_ms_{sampler}"] = (time.perf_counter() - start) / 10 * 1000

    cpu.train()
    with FlopCounterMode(display=False) as counter:
        cpu.compute_loss(data).backward()
    flops = counter.get_total_flops()
    step_s = 64 / out["cpu_samples_per_s"]
    out["cpu_step_gflop"] = flops / 1e9
    out["cpu_step_gflop_per_s"] = flops / step_s / 1e9
    out["matmul_gflop_per_s"] = {"fp32": matmul_rate(torch.float32) / 1e9, "bf16": matmul_rate(torch.bfloat16) / 1e9}
    out["cpu_step_fraction_of_bf16_matmul"] = out["cpu_step_gflop_per_s"] / out["matmul_gflop_per_s"]["bf16"]

    out["cpu_profile_precision"] = precision(args.steps)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
