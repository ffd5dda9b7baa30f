"""Diagnostic ladder between rungs 0 and 1: frozen, cached image features of the pretrained encoder.

    python benchmarks/ladder_frozen.py --name frozen_l3 --encoder <pretrain run>/encoder --layer layer3

The same demos, denoiser, budget and evaluation as rung 0 (benchmarks/ladder_state.py), but the policy sees
what the image policy sees: the agent and wrist views (through the pretrained encoder's visual tower, frozen,
its features cached once per frame like the goal embeddings) and the 4-d robot state, with the task as a
one-hot vector (an oracle prompt, as rung 1). A trainable Linear + LayerNorm + ReLU per view maps the cached
features (``--layer``: the pooled 512-d vector, or the flattened layer3 / layer4 map, which keeps where things
are) to 256 features. A training step is then an MLP step: the question is whether frozen features carry what
the tasks need, at a small fraction of the cost of training the convnet.

Evaluation renders both views only at the steps a chunk is predicted from. One JSON line to --results.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from ladder_state import StatePolicy, common_parser, evaluate, parse, record, select_tasks, train_policy
from tqdm import tqdm

from robomutual.data.episodes import demo_for, index_episodes
from robomutual.encoders import MultimodalEncoder
from robomutual.policy.normalization import MinMax

LAYERS = ("pooled", "layer3", "layer4")


@torch.no_grad()
def tower_features(encoder: MultimodalEncoder, frames: np.ndarray, layer: str, batch: int = 256) -> torch.Tensor:
    """(N, F) float32 features of uint8 (N, H, W, 3) frames from the encoder's torchvision ResNet backbone."""
    net = encoder.visual_tower.backbone
    out = []
    for start in range(0, len(frames), batch):
        x = encoder.preprocess(torch.from_numpy(np.ascontiguousarray(frames[start:start + batch])))
        h = net.maxpool(net.relu(net.bn1(net.conv1(x))))
        h = net.layer3(net.layer2(net.layer1(h)))
        if layer != "layer3":
            h = net.layer4(h)
            h = net.avgpool(h) if layer == "pooled" else h
        out.append(h.flatten(1))
    return torch.cat(out)


class ZScore:
    def __init__(self, x: torch.Tensor) -> None:
        self.mean, self.std = x.mean(0), x.std(0) + 1e-3

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class ViewHeads(torch.nn.Module):
    """[state (4) | agent features (F) | wrist features (F)] -> [state | 256 | 256]."""

    def __init__(self, feature_dim: int, width: int = 256) -> None:
        super().__init__()
        self.f = feature_dim
        self.agent, self.wrist = (torch.nn.Sequential(torch.nn.Linear(feature_dim, width), torch.nn.LayerNorm(width),
                                                      torch.nn.ReLU()) for _ in range(2))
        self.out_dim = 4 + 2 * width

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x[:, :4], self.agent(x[:, 4:4 + self.f]), self.wrist(x[:, 4 + self.f:])], -1)


def main() -> None:
    p = common_parser(__doc__)
    p.add_argument("--encoder", type=Path, required=True, help="a saved encoder folder (torchvision ResNet tower)")
    p.add_argument("--layer", default="layer3", choices=LAYERS)
    p.add_argument("--data_root", type=Path, default=Path("data"))
    p.add_argument("--results", type=Path, default=Path("outputs/benchmarks/ladder_frozen/results.jsonl"))
    args = parse(p)
    start = time.perf_counter()
    encoder = MultimodalEncoder.load(args.encoder).eval()
    specs = select_tasks(args)
    task_ids = {s.name: i for i, s in enumerate(specs)}
    demos, kept = [], dict.fromkeys(task_ids, 0)
    for ref in tqdm(index_episodes(args.data_root / f"{args.suite}_96px"), desc="cache features", mininterval=10):
        if ref.task not in kept or kept[ref.task] >= args.demos:  # demos in generation order: the first --demos
            continue
        kept[ref.task] += 1
        demo = demo_for(ref)
        obs = [torch.from_numpy(demo.robot_states()).float()]
        obs += [tower_features(encoder, demo.frames(view), args.layer) for view in ("agent", "wrist")]
        demos.append({"task": task_ids[ref.task], "obs": torch.cat(obs, -1).numpy(), "actions": demo.actions()})
    feature_dim = (demos[0]["obs"].shape[1] - 4) // 2
    t_cache = time.perf_counter() - start

    def make_model(cfg, obs, actions):
        heads = ViewHeads(feature_dim)
        return StatePolicy(cfg, obs.shape[1], len(specs), ZScore(obs), MinMax.fit(actions, "action"), heads,
                           heads.out_dim)

    model = train_policy(demos, len(specs), args, make_model)
    t_train = time.perf_counter() - start - t_cache

    def observe(steps):
        state = torch.from_numpy(np.stack([o["state"] for o, _ in steps])).float()
        views = [tower_features(encoder, np.stack([o[view] for o, _ in steps]), args.layer)
                 for view in ("agentview", "wrist")]
        return torch.cat([state, *views], -1)

    for namespace in args.episodes_from:
        t_eval = time.perf_counter()
        result = {"name": args.name, "episodes_from": namespace, "layer": args.layer, "feature_dim": feature_dim,
                  **evaluate(model, specs, args, observe, render=True, namespace=namespace),
                  "seconds": {"cache": round(t_cache), "train": round(t_train),
                              "eval": round(time.perf_counter() - t_eval)},
                  "args": {k: str(v) for k, v in vars(args).items()}}
        record(result, args.results)


if __name__ == "__main__":
    main()
