"""GPU smoke test: the whole pipeline (demos -> pretrain -> embed -> train -> eval: `robomutual quickstart --tiny`)
on CUDA and on the CPU of the same machine, compared.

    python benchmarks/gpu_smoke.py                 # on a machine with a CUDA GPU (refused elsewhere)
    python benchmarks/gpu_smoke.py --cpu_only      # both runs on the CPU: checks this script, not the GPU

The CPU run hides the GPU (CUDA_VISIBLE_DEVICES=""), the CUDA run sees it: pretraining and training pick CUDA
themselves, embedding and evaluation run with their default --device=auto. Floating point differs between the two
devices, so the check is a tolerance, not equality: the visual goal embeddings of the same demos agree in cosine
(>= 0.99 on average), the policy's training losses within 10%, and both runs finish with finite numbers. Prints a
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
    print(json.dumps(result), flush=True)
    args.results.parent.mkdir(parents=True, exist_ok=True)
    with args.results.open("a") as f:
        f.write(json.dumps(result) + "\n")
    if not result["passed"]:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
