"""The whole pipeline on LIBERO, timed: record episodes in LIBERO's layout -> embed -> train -> evaluate.

    MUJOCO_GL=egl python benchmarks/libero_pipeline.py --suite libero_goal --tasks 2 --out /tmp/libero_pipeline

LIBERO ships no scripted experts and its datasets cannot be downloaded here, so the episodes are recorded
from the LIBERO env itself with random actions: real LIBERO scenes, cameras, robot states and file layout
(read back through the same reader as the official files), but not demonstrations of the task. The point is
that every stage runs on LIBERO and how long each takes; success is expected to be 0. With the official
datasets, point `robomutual embed/train --dataset` at them instead (docs/data.md, LIBERO section).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def record(suite: str, tasks: int, episodes: int, steps: int, size: int, out: Path) -> list[str]:
    from robomutual.envs.episode_file import Episode, EpisodeFileWriter
    from robomutual.envs.libero_env import LiberoEnv, libero_task_list

    names = [name for name, _ in libero_task_list(suite)[:tasks]]
    for t, name in enumerate(names):
        env = LiberoEnv(suite, name, image_size=size)
        writer = EpisodeFileWriter(out / f"{name}_demo.hdf5", "Libero_Tabletop_Manipulation", env.task_description,
                                   {"task": name, "suite": suite})
        rng = np.random.default_rng(t)
        for e in range(episodes):
            obs, _ = env.reset(options={"init_state": e})
            ep = Episode(seed=e)
            for _ in range(steps):
                action = rng.uniform(-0.5, 0.5, 7)
                ep.frames.setdefault("agentview", []).append(obs["agentview"])
                ep.frames.setdefault("wrist", []).append(obs["wrist"])
                ep.robot_states.append(obs["state"])
                ep.states.append(env.sim_state())
                ep.joint_states.append(np.zeros(7))
                obs, reward, _, _, info = env.step(action)
                ep.actions.append(action.astype(np.float32))
                ep.rewards.append(reward)
            ep.success = bool(info["is_success"])
            writer.add(ep)
        writer.close()
        env.close()
    return names


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_goal")
    parser.add_argument("--tasks", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--record_steps", type=int, default=20)
    parser.add_argument("--train_steps", type=int, default=5)
    parser.add_argument("--eval_steps", type=int, default=10)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--out", type=Path, default=Path("outputs/libero_pipeline"))
    args = parser.parse_args()

    from robomutual.embed import embed_dataset
    from robomutual.encoders import EncoderConfig, MultimodalEncoder
    from robomutual.eval.run import EvalConfig, evaluate
    from robomutual.policy.configuration import PolicyConfig
    from robomutual.policy.train import TrainConfig, train

    seconds: dict[str, float] = {}
    t = time.perf_counter()
    names = record(args.suite, args.tasks, args.episodes, args.record_steps, args.size, args.out / "episodes")
    seconds["record"] = time.perf_counter() - t

    t = time.perf_counter()
    encoder = MultimodalEncoder(EncoderConfig(visual="resnet18", image_size=64)).eval()
    encoder.save(args.out / "encoder")
    embeddings = embed_dataset(encoder, args.out / "episodes", paraphrases=False)
    embeddings.save(args.out / "embeddings.safetensors")
    seconds["embed"] = time.perf_counter() - t

    t = time.perf_counter()
    run = train(TrainConfig(dataset=str(args.out / "episodes"), embeddings=str(args.out / "embeddings.safetensors"),
                            encoder_dir=str(args.out / "encoder"), policy=PolicyConfig(profile="cpu", train_modality="visual"),
                            steps=args.train_steps, batch_size=16, warmup_steps=1, save_every=args.train_steps,
                            output_dir=args.out / "train", progress=False))
    seconds["train"] = time.perf_counter() - t

    t = time.perf_counter()
    folder = evaluate(EvalConfig(policy=str(run / "checkpoints" / "last"), suite=args.suite, tasks=names[:1],
                                 prompt="text", episodes=1, max_steps=args.eval_steps, image_size=args.size,
                                 execution="receding", workers=0, videos_per_task=1,
                                 output_dir=args.out / "eval"))
    seconds["eval"] = time.perf_counter() - t
    info = json.loads((folder / "eval_info.json").read_text())
    print(json.dumps({"suite": args.suite, "tasks": names, "seconds": {k: round(v, 1) for k, v in seconds.items()},
                      "eval_episodes": len(info["per_episode"]), "eval_steps": info["per_episode"][0]["steps"],
                      "pc_success": info["aggregated"]["pc_success"]}, indent=2))


if __name__ == "__main__":
    main()
