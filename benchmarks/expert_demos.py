"""Built-in benchmark: expert success per task, generation throughput, disk per demo.

    python benchmarks/expert_demos.py --episodes 20 --suites ambiguous mt10 --size 96 --workers 2

1. Expert success: ``--episodes`` randomised episodes per task of each suite (physics only: success does
   not depend on rendering).
2. Rendering: two-view observations per second in one process with MuJoCo's default quality (baseline)
   and with our settings (multisampling, shadows, reflections off), measured back to back.
3. Generation: ``robomutual demos`` throughput in rendered two-view steps/s with ``--workers`` processes,
   and the disk per demo, on ``--gen_demos`` demos of every task of the ambiguous suite.
Prints a JSON summary; run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from robomutual.envs.demos import make_jobs, run_expert_episode, run_jobs, summarize
from robomutual.envs.metaworld_env import MetaWorldTaskEnv
from robomutual.envs.tasks import suite_tasks


def expert_success(suite: str, episodes: int) -> dict[str, float]:
    out = {}
    for spec in suite_tasks(suite):
        env = MetaWorldTaskEnv(spec, image_size=32, render_images=False, max_steps=spec.max_steps)
        wins = sum(run_expert_episode(env, seed=10_000 + i).success for i in range(episodes))
        env.close()
        out[spec.name] = wins / episodes
        print(f"  {suite}/{spec.name:<28} {wins}/{episodes}", flush=True)
    return out


def render_rate(size: int, fast: bool, frames: int = 150) -> float:
    env = MetaWorldTaskEnv("faucet-open", image_size=size, render_images=False)
    env.reset(seed=0)
    model, data = env._env.model, env._env.data
    if fast:
        from robomutual.envs.rendering import FastRenderer

        renderer = FastRenderer(model, size)
        draw = lambda cam: renderer.render(data, cam)  # noqa: E731
    else:
        model.vis.quality.offsamples = 4  # MuJoCo's default quality
        renderer = mujoco.Renderer(model, size, size)

        def draw(cam):
            renderer.update_scene(data, camera=cam)
            return renderer.render()
    draw("corner4")
    start = time.perf_counter()
    for _ in range(frames):
        draw("corner4")
        draw("gripperPOV")
    rate = frames / (time.perf_counter() - start)
    renderer.close()
    env.close()
    return rate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--suites", nargs="+", default=["ambiguous", "mt10"])
    p.add_argument("--size", type=int, default=96)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--gen_demos", type=int, default=4)
    p.add_argument("--out", type=Path, default=None, help="keep the generated files here")
    args = p.parse_args()

    result: dict[str, object] = {"episodes_per_task": args.episodes, "image_size": args.size}
    if args.episodes:
        result["expert_success"] = {s: expert_success(s, args.episodes) for s in args.suites}
    base, fast = render_rate(args.size, fast=False, frames=30), render_rate(args.size, fast=True)
    result["render_two_view_per_s"] = {"default_quality": base, "fast": fast, "ratio": fast / base}
    print(f"two-view renders/s at {args.size}px: default {base:.1f}, fast {fast:.1f} ({fast / base:.1f}x)", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        jobs = make_jobs("ambiguous", out, args.gen_demos, 0, args.size, None, 2.0)
        start = time.perf_counter()
        results = run_jobs(jobs, args.workers)
        wall = time.perf_counter() - start
        summary = summarize(results)
        steps = summary["worker_steps"]
        result["generation"] = {
            "workers": args.workers, "demos": summary["total_demos"], "steps": steps, "wall_s": wall,
            "two_view_steps_per_s": steps / wall, "bytes_per_demo": summary["bytes_per_demo"],
            "mean_demo_length": float(np.mean([n for r in results for n in r.episode_lengths])),
            "ratio_vs_one_process_fast_render": (steps / wall) / fast,
        }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
