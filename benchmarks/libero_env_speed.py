"""LIBERO env steps/s with two cameras rendered, with our rendering settings vs LIBERO's default, in one process.

    MUJOCO_GL=egl python benchmarks/libero_env_speed.py --suite libero_goal --size 128 --steps 60

Our settings: no multisampling (vis.quality.offsamples = 0), no shadows, reflections or skybox. Needs the
`libero` extra. Measure on a quiet machine: any other CPU load changes the numbers.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def steps_per_second(suite: str, task: int, size: int, steps: int, fast: bool) -> float:
    from robomutual.envs.libero_env import LiberoEnv

    env = LiberoEnv(suite, task, image_size=size, fast_render=fast)
    try:
        env.reset(options={"init_state": 0})
        rng = np.random.default_rng(0)
        env.step(rng.uniform(-1, 1, 7))  # first render compiles shaders: not timed
        start = time.perf_counter()
        for _ in range(steps):
            env.step(rng.uniform(-1, 1, 7))
        return steps / (time.perf_counter() - start)
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_goal")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=60)
    args = parser.parse_args()
    fast = steps_per_second(args.suite, args.task, args.size, args.steps, fast=True)
    default = steps_per_second(args.suite, args.task, args.size, args.steps, fast=False)
    print(json.dumps({"suite": args.suite, "size": args.size, "cameras": ["agentview", "robot0_eye_in_hand"],
                      "steps_per_s_ours": round(fast, 2), "steps_per_s_libero_default": round(default, 2),
                      "ratio": round(fast / default, 2)}, indent=2))


if __name__ == "__main__":
    main()
