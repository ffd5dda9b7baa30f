"""Evaluation throughput: the per-worker loop (1 and 2 worker processes) against batched evaluation at N = 1, 4, 16.

    robomutual quickstart                      # once, for data/ambiguous_96px
    python benchmarks/eval_batched.py [--episodes 3] [--device cpu]

Trains the quickstart's `cpu` policy for one step on the quickstart's demos (goals from a small random encoder):
its actions are arbitrary, so no episode succeeds early and every episode runs the full 120 steps, which makes the
modes' episodes equal in cost. Then evaluates the same jobs (text prompts, receding horizon of 6, 96 px cameras,
--episodes per task on the 10 tasks, no videos) each way in this process's children and prints episodes/s per mode and the
ratio to the per-worker loop with 2 workers (the quickstart's default), one JSON line each; first, what a step costs:
an environment step with and without rendering, and one DDPM policy call at batch 1 and 4 (2 threads).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


# no torch at the top: spawned environment processes import this module, and the CLI's imports none either
def make_policy(data_root: Path, out: Path) -> Path:
    import torch

    from robomutual.embed import embed_dataset
    from robomutual.encoders import EncoderConfig, MultimodalEncoder
    from robomutual.policy.configuration import PolicyConfig
    from robomutual.policy.train import TrainConfig, train

    checkpoint = out / "policy" / "checkpoints" / "last"
    if (checkpoint / "model.safetensors").is_file():
        return checkpoint
    torch.manual_seed(0)
    MultimodalEncoder(EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)).save(out / "encoder")
    encoder = MultimodalEncoder.load(out / "encoder")
    embed_dataset(encoder, data_root / "ambiguous_96px").save(out / "embeddings.safetensors")
    train(TrainConfig(dataset=str(data_root / "ambiguous_96px"), embeddings=str(out / "embeddings.safetensors"),
                      encoder_dir=str(out / "encoder"), policy=PolicyConfig(profile="cpu"), steps=1, batch_size=8,
                      warmup_steps=1, goal_check_every=0, output_dir=out / "policy", progress=False))
    return checkpoint


def step_costs(policy: Path) -> dict[str, float]:
    """ms per environment step with and without rendering, and per batched policy call at batch 1 and 4."""
    import time

    import numpy as np
    import torch

    from robomutual.envs.factory import make_env
    from robomutual.policy.inference import Policy, TextPrompt
    from robomutual.serving.sampler import sample_rows

    env = make_env("ambiguous", "drawer-open", 96, 120)
    obs, _ = env.reset(seed=0, options={"init_state": 0})
    out = {}
    for render in (True, False):
        env.render_images = render
        start = time.perf_counter()
        for _ in range(50):
            env.step(np.zeros(env.action_space.shape, np.float32))
        out[f"env_step_ms_render_{str(render).lower()}"] = round((time.perf_counter() - start) * 20, 2)
    env.close()
    torch.set_num_threads(2)
    model = Policy.from_pretrained(policy)
    goal = model.goal_vector(TextPrompt("open the drawer"))
    for batch in (1, 4):
        rows = [torch.as_tensor(obs["agentview"])[None], torch.as_tensor(obs["wrist"])[None],
                torch.as_tensor(obs["state"], dtype=torch.float32)[None]]
        args = ([rows[0]] * batch, [rows[1]] * batch, [rows[2]] * batch, [goal] * batch)
        sample_rows(model.model, *args, [torch.Generator().manual_seed(i) for i in range(batch)])  # warm-up
        start = time.perf_counter()
        for _ in range(5):
            sample_rows(model.model, *args, [torch.Generator().manual_seed(i) for i in range(batch)])
        out[f"policy_call_ms_batch_{batch}"] = round((time.perf_counter() - start) * 200, 1)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data_root", type=Path, default=Path("data"))
    p.add_argument("--out", type=Path, default=Path("outputs/benchmarks/eval_batched"))
    p.add_argument("--episodes", type=int, default=3, help="per task (10 tasks)")
    p.add_argument("--device", default="cpu")
    args = p.parse_args()
    from robomutual.eval.batched import run_episodes_batched
    from robomutual.eval.rollout import WorkerSettings, run_episodes
    from robomutual.eval.run import EvalConfig, make_jobs

    policy = make_policy(args.data_root, args.out)
    print(json.dumps(step_costs(policy)), flush=True)
    # no videos: a recorded episode renders every step, the others only the steps whose observation the policy reads
    jobs = make_jobs(EvalConfig(policy=str(policy), prompt="text", episodes=args.episodes, videos_per_task=0))
    settings = WorkerSettings(str(policy), None, 96, 120, True, None, "receding", device=args.device)
    modes = {"per-worker loop, 1 worker": lambda: run_episodes(jobs, settings, 1, progress=False),
             "per-worker loop, 2 workers": lambda: run_episodes(jobs, settings, 2, progress=False)}
    for n in (1, 4, 16):
        modes[f"batched, {n} envs"] = lambda n=n: run_episodes_batched(jobs, settings, n, threads=2, progress=False)
    rates = {}
    for name, run in modes.items():
        start = time.perf_counter()
        results = run()
        seconds = time.perf_counter() - start
        rates[name] = len(results) / seconds
        steps = sum(r.steps for r in results)
        print(json.dumps({"mode": name, "episodes": len(results), "env_steps": steps, "seconds": round(seconds, 1),
                          "episodes_per_s": round(rates[name], 3)}), flush=True)
    base = rates["per-worker loop, 2 workers"]
    print(json.dumps({f"{name} / per-worker loop, 2 workers": round(rate / base, 2) for name, rate in rates.items()}))


if __name__ == "__main__":
    main()
