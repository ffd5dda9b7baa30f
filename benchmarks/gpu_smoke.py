"""GPU smoke test: the whole pipeline (demos -> pretrain -> embed -> train -> eval: `robomutual quickstart --tiny`)
on CUDA and on the CPU of the same machine, compared.

    python benchmarks/gpu_smoke.py                 # on a machine with a CUDA GPU (refused elsewhere)
    python benchmarks/gpu_smoke.py --cpu_only      # both runs on the CPU: checks this script, not the GPU

The CPU run hides the GPU (CUDA_VISIBLE_DEVICES=""), the CUDA run sees it: pretraining and training pick CUDA
themselves, embedding and evaluation run with their default --device=auto. Floating point differs between the two
devices, so the check is a tolerance, not equality: the visual goal embeddings of the same demos agree in cosine
(>= 0.99 on average), the policy's training losses within 10%, and both runs finish with finite numbers. Then bf16 on
the device: the CUDA run's policy acts with `--bf16=true` within 0.05 (in the env's action units) of fp32 on the same
observation, prompt and noise, and a few training steps with `--policy.bf16=true` give finite losses. Prints a
JSON line and appends it to --results; exits 1 when a check fails.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch
from safetensors.torch import load_file


def run_quickstart(out: Path, hide_gpu: bool) -> float:
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    if hide_gpu:
        env["CUDA_VISIBLE_DEVICES"] = ""
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "robomutual.cli", "quickstart", "--tiny", f"--output_dir={out}",
                    f"--data_root={out / 'data'}"], env=env, check=True)
    return time.perf_counter() - start


def losses(run: Path) -> list[float]:
    history = run / "train" / "history.jsonl"
    return [json.loads(line)["loss"] for line in history.read_text().splitlines() if '"loss"' in line]


def compare(cpu: Path, gpu: Path) -> dict:
    a, b = (load_file(str(r / "embeddings.safetensors")) for r in (cpu, gpu))
    cosine = torch.nn.functional.cosine_similarity(a["visual"].float(), b["visual"].float(), dim=-1)
    la, lb = losses(cpu), losses(gpu)
    relative = [abs(x - y) / max(abs(x), 1e-8) for x, y in zip(la, lb, strict=True)]
    finite = all(torch.isfinite(torch.tensor(v)).all() for v in (la, lb)) and bool(torch.isfinite(b["visual"]).all())
    checks = {"embedding_cosine_mean": float(cosine.mean()), "loss_relative_max": max(relative, default=0.0),
              "finite": finite}
    checks["passed"] = bool(finite and checks["embedding_cosine_mean"] >= 0.99 and checks["loss_relative_max"] <= 0.10)
    return checks


def bf16_checks(run: Path, device: str) -> dict:
    """bf16 when acting (against fp32, same inputs and noise) and when training (a few steps), on ``device``."""
    import numpy as np

    from robomutual.policy.inference import Policy, TextPrompt
    from robomutual.policy.train import TrainConfig, train

    checkpoint = run / "train" / "checkpoints" / "last"
    chunks = []
    for bf16 in ("false", "true"):
        policy = Policy.from_pretrained(checkpoint, seed=0, device=device, bf16=bf16)
        size = policy.model.cfg.image_size
        rng = np.random.default_rng(0)
        obs = {"agentview": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
               "wrist": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
               "state": np.zeros(policy.model.cfg.state_dim, np.float32)}
        chunks.append(policy.select_action(obs, TextPrompt("open the drawer")))
    config = json.loads((checkpoint / "config.json").read_text())
    trained = train(TrainConfig(dataset=config["dataset"], embeddings=config["embeddings"],
                                encoder_dir=config["encoder_dir"], policy=_bf16_policy(config["policy"]), steps=4,
                                batch_size=4, warmup_steps=1, log_every=1, output_dir=run / "bf16_train",
                                progress=False, threads=1))
    bf16_losses = [json.loads(line)["loss"] for line in (trained / "history.jsonl").read_text().splitlines()
                   if '"loss"' in line]
    return {"bf16_action_max_diff": float(np.abs(chunks[0] - chunks[1]).max()),
            "bf16_train_finite": bool(torch.isfinite(torch.tensor(bf16_losses)).all())}


def _bf16_policy(saved: dict):
    from robomutual.policy.configuration import PolicyConfig

    return PolicyConfig.from_dict({**saved, "bf16": True})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("outputs/benchmarks/gpu_smoke"))
    p.add_argument("--cpu_only", action="store_true", help="run both sides on the CPU (checks the script itself)")
    p.add_argument("--results", type=Path, default=Path("outputs/benchmarks/gpu_smoke/results.jsonl"))
    args = p.parse_args()
    if not args.cpu_only and not torch.cuda.is_available():
        raise SystemExit("torch sees no CUDA device here: run this on a GPU machine (or --cpu_only to check the script)")
    seconds = {"cpu": run_quickstart(args.out / "cpu", hide_gpu=True),
               "gpu": run_quickstart(args.out / "gpu", hide_gpu=args.cpu_only)}
    result = {"device": "cpu (both)" if args.cpu_only else torch.cuda.get_device_name(0),
              "torch": torch.__version__, "seconds": {k: round(v, 1) for k, v in seconds.items()},
              **compare(args.out / "cpu", args.out / "gpu")}
    bf16 = bf16_checks(args.out / "gpu", "cpu" if args.cpu_only else "cuda")
    result.update(bf16)
    result["passed"] = bool(result["passed"] and bf16["bf16_action_max_diff"] <= 0.05 and bf16["bf16_train_finite"])
    print(json.dumps(result), flush=True)
    args.results.parent.mkdir(parents=True, exist_ok=True)
    with args.results.open("a") as f:
        f.write(json.dumps(result) + "\n")
    if not result["passed"]:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
