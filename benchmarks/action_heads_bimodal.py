"""Which action heads keep both modes of multimodal demonstrations: an expert that goes round an obstacle either way.

    python benchmarks/action_heads_bimodal.py                 # every head, 100 episodes each, about 3 minutes
    python benchmarks/action_heads_bimodal.py --heads regression flow --steps 1000

A point robot starts below a round obstacle and must reach a goal above it. Each demonstration goes round the
obstacle on the left or on the right, by a coin flip, from the same start distribution: human teleoperation data
looks like this (two operators, two habits), scripted experts usually do not. Every head is trained on the same
demos with the package's residual MLP and ``robomutual.policy.heads`` (the observation: the robot's 2-d position),
then rolled out closed loop, a chunk of actions executed per prediction.

A head that models the action distribution commits to one side per episode and gets round; a deterministic head
regresses to the mean of the two modes, which points straight at the obstacle. Prints, per head: success, collisions,
and the share of successful episodes that went left (about 50% for a head that keeps both modes), and appends a JSON
line to --results.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.heads import make_head
from robomutual.policy.networks import ResidualMLPDenoiser
from robomutual.runtime import configure_threads

HEADS = {"ddpm (epsilon)": {"head": "ddpm"}, "ddpm (x0)": {"head": "ddpm", "prediction": "sample"},
         "flow": {"head": "flow"}, "regression": {"head": "regression"}}
START, GOAL, RADIUS, SPEED = np.array([0.0, -1.0]), np.array([0.0, 1.0]), 0.35, 0.08
# every demo and episode starts within this of START, whichever side its demo goes: the start says nothing of the side
START_NOISE = 0.01


def expert_episode(rng: np.random.Generator, max_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(positions, actions) of one demo: round the obstacle by a waypoint on a side drawn by a coin, then up."""
    side = rng.choice([-1.0, 1.0])
    waypoint = np.array([side * (RADIUS + 0.25), 0.0])
    p = START + rng.uniform(-START_NOISE, START_NOISE, 2)
    positions, actions = [], []
    for _ in range(max_steps):
        target = waypoint if p[1] < -0.02 else GOAL
        step = target - p
        action = step / max(np.linalg.norm(step) / SPEED, 1.0)  # at most SPEED per step
        positions.append(p.copy())
        actions.append(action / SPEED)  # in [-1, 1]
        p = p + action
        if np.linalg.norm(p - GOAL) < 0.05:
            break
    return np.array(positions, np.float32), np.array(actions, np.float32)


def training_rows(demos: list[tuple[np.ndarray, np.ndarray]], chunk: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(position, chunk of the next actions, padded with the last) for every step of every demo."""
    obs, chunks = [], []
    for positions, actions in demos:
        n = len(actions)
        rows = np.minimum(np.arange(n)[:, None] + np.arange(chunk)[None], n - 1)
        obs.append(positions)
        chunks.append(actions[rows])
    return torch.from_numpy(np.concatenate(obs)), torch.from_numpy(np.concatenate(chunks))


def train(settings: dict, obs: torch.Tensor, chunks: torch.Tensor, args: argparse.Namespace):
    draws = 1 if settings["head"] == "regression" else args.noise_samples
    cfg = PolicyConfig(profile="custom", chunk=args.chunk, action_dim=2, state_dim=2, mlp_width=256, dropout=0.0,
                       noise_samples=draws, **settings)
    torch.manual_seed(args.seed)
    head = make_head(cfg)
    net = ResidualMLPDenoiser(cfg, 0, noisy_input=head.noisy_input)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    g = torch.Generator().manual_seed(args.seed)
    for _ in range(args.steps):
        idx = torch.randint(0, len(obs), (args.batch,), generator=g).repeat_interleave(draws)
        state = obs[idx]
        loss = head.loss(lambda t, x: net(state[:, :0], t, x, state), chunks[idx], g).mean()  # noqa: B023
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    return cfg, head, net.eval()


@torch.no_grad()
def rollout(cfg: PolicyConfig, head, net, args: argparse.Namespace) -> dict:
    """All episodes in lockstep; an episode fails when it enters the obstacle or runs out of steps."""
    rng = np.random.default_rng(args.seed + 1)
    p = START + rng.uniform(-START_NOISE, START_NOISE, (args.episodes, 2))
    done, won, hit = np.zeros(args.episodes, bool), np.zeros(args.episodes, bool), np.zeros(args.episodes, bool)
    side = np.zeros(args.episodes)  # the x where an episode crossed y = 0
    g = torch.Generator().manual_seed(args.seed + 2)
    for _ in range(args.max_steps // args.chunk):
        state = torch.from_numpy(p.astype(np.float32))
        chunk = head.sample(lambda t, x: net(state[:, :0], t, x, state), len(p), (cfg.chunk, 2), g,  # noqa: B023
                            torch.device("cpu")).clamp(-1, 1).numpy()
        for action in chunk.transpose(1, 0, 2):
            live = ~done
            before = p[:, 1].copy()
            p[live] += action[live] * SPEED
            crossed = live & (before < 0) & (p[:, 1] >= 0)
            side[crossed] = p[crossed, 0]
            hit |= live & (np.linalg.norm(p, axis=1) < RADIUS)
            won |= live & ~hit & (np.linalg.norm(p - GOAL, axis=1) < 0.1)
            done |= hit | won
    left = float((side[won] < 0).mean()) if won.any() else float("nan")
    return {"success": 100 * float(won.mean()), "collisions": 100 * float(hit.mean()),
            "left_of_successes": 100 * left}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--heads", nargs="+", default=list(HEADS), help=f"any of {list(HEADS)}")
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--noise_samples", type=int, default=4)
    p.add_argument("--chunk", type=int, default=4)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--max_steps", type=int, default=80)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--results", type=Path, default=Path("outputs/benchmarks/action_heads_bimodal/results.jsonl"))
    args = p.parse_args()
    unknown = sorted(set(args.heads) - set(HEADS))
    if unknown:
        p.error(f"--heads: {unknown} are not among {list(HEADS)}")
    configure_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    demos = [expert_episode(rng, args.max_steps) for _ in range(args.demos)]
    expert_left = float(np.mean([d[0][np.argmax(d[0][:, 1] >= 0), 0] < 0 for d in demos]))
    obs, chunks = training_rows(demos, args.chunk)
    print(f"{args.demos} demos, {100 * expert_left:.0f}% of them round the left; {len(obs)} training rows")
    print("| head | success | collisions | successes that went left | train s |")
    print("|---|---|---|---|---|")
    results = {}
    for name in args.heads:
        start = time.perf_counter()
        cfg, head, net = train(HEADS[name], obs, chunks, args)
        seconds = time.perf_counter() - start
        results[name] = {**rollout(cfg, head, net, args), "train_seconds": round(seconds, 1)}
        r = results[name]
        print(f"| {name} | {r['success']:.0f}% | {r['collisions']:.0f}% | {r['left_of_successes']:.0f}% | "
              f"{seconds:.0f} |", flush=True)
    args.results.parent.mkdir(parents=True, exist_ok=True)
    with args.results.open("a") as f:
        f.write(json.dumps({"results": results, "expert_left": expert_left,
                            "args": {k: str(v) for k, v in vars(args).items()}}) + "\n")


if __name__ == "__main__":
    main()
