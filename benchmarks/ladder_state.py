"""Diagnostic ladder, rung 0: the privileged-state policy, the ceiling of imitation with these demos.

    python benchmarks/ladder_state.py --name rung0                      # the quickstart's budget before 2026-12-18
    python benchmarks/ladder_state.py --name rung0_k8_emaw --noise_samples 8 --ema 0.9999 --ema_power 0.75  # today's
    python benchmarks/ladder_state.py --name rung0_c16x8 --chunk 16 --execute 8
    python benchmarks/ladder_state.py --name rung0_x0 --noise_samples 8 --ema 0.9999 --ema_power 0.75 --lr 1e-3 \\
        --prediction sample                                            # one action head against another (--head)

Replays the scripted experts from the seeds the training demos are generated with (episode_seed(seed, task,
attempt), keeping the first ``--demos`` successful episodes of each task: the same demos as the image dataset,
without rendering), and trains the quickstart's residual MLP with the package's action head (``--head``: by
default the paper's DDPM T=25 epsilon denoiser; chunk, min-max actions, the same steps, batch, learning-rate
schedule and early-frame oversampling) on Meta-World's 39-d observation (hand, gripper, object poses, the goal position) plus the task as a one-hot vector (an oracle
prompt: the observation alone does not tell reach from pick-place or faucet-open from faucet-close at the
start). No images and no encoder: where this policy fails, the demos, the action representation, the chunking or
the episode length are at fault, not vision or prompting.

Evaluation runs each task's episodes in lockstep (one batched policy call) without rendering, on the evaluation seeds of
``robomutual eval`` (never a demo seed), ``--max_steps`` 120 with early stop at the first success (the
quickstart's protocol); the chunk is executed for ``--execute`` steps, then re-predicted. Prints a JSON line with
success per task and the 95% Wilson interval, and appends it to --results.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from robomutual.envs.demos import episode_seed
from robomutual.envs.experts import make_expert
from robomutual.envs.metaworld_env import MetaWorldTaskEnv
from robomutual.envs.tasks import suite_tasks
from robomutual.eval.metrics import wilson_interval
from robomutual.eval.run import eval_seed
from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.heads import make_head
from robomutual.policy.networks import ResidualMLPDenoiser
from robomutual.policy.normalization import MinMax
from robomutual.runtime import configure_threads
from robomutual.training import ema_decay, update_ema, warmup_cosine


def expert_demos(specs, num_demos: int, seed: int) -> list[dict]:
    """The first ``num_demos`` successful expert episodes of each task, as (39-d obs, action) per step."""
    demos = []
    for task_id, spec in enumerate(tqdm(specs, desc="expert demos (no rendering)", mininterval=10)):
        env = MetaWorldTaskEnv(spec, render_images=False)
        attempt = kept = 0
        while kept < num_demos:
            expert = make_expert(spec.name)
            _, info = env.reset(seed=episode_seed(seed, spec.key, attempt))
            attempt += 1
            obs, actions, success = [], [], False
            for _ in range(env.max_steps):
                obs.append(info["expert_obs"].astype(np.float32))
                action = np.clip(expert.get_action(info["expert_obs"]), -1.0, 1.0).astype(np.float32)
                _, _, terminated, truncated, info = env.step(action)
                actions.append(action)
                if info["is_success"]:
                    success = True
                    break
                if terminated or truncated:
                    break
            if success:
                demos.append({"task": task_id, "obs": np.stack(obs), "actions": np.stack(actions)})
                kept += 1
        env.close()
    return demos


class StatePolicy(torch.nn.Module):
    """The quickstart's residual MLP and the package's action head (``--head``) on (normalised 39-d observation ++
    one-hot task) instead of image features."""

    def __init__(self, cfg: PolicyConfig, obs_dim: int, num_tasks: int, obs_norm, action_norm: MinMax,
                 head: torch.nn.Module | None = None, head_dim: int = 0):
        """``obs_norm`` has ``normalize``; the first 4 entries of an observation are the robot state (hand, gripper).
        ``head`` (optional) maps the normalised observation to ``head_dim`` features before the network."""
        super().__init__()
        self.cfg, self.num_tasks, self.obs_norm, self.action_norm = cfg, num_tasks, obs_norm, action_norm
        self.head = head if head is not None else torch.nn.Identity()
        self.action_head = make_head(cfg)
        self.denoiser = ResidualMLPDenoiser(cfg, (head_dim or obs_dim) + num_tasks,
                                            noisy_input=self.action_head.noisy_input)

    def inputs(self, obs: torch.Tensor, task: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.obs_norm.normalize(obs)
        return torch.cat([self.head(x), torch.nn.functional.one_hot(task, self.num_tasks).float()], -1), x[:, :4]

    def loss(self, obs, task, actions, generator, noise_samples: int = 1) -> torch.Tensor:
        feats, state = self.inputs(obs, task)
        # several noise draws per observation: the network sees K x the samples per (costly) observation encoding
        feats, state, actions = (x.repeat_interleave(noise_samples, 0) for x in (feats, state, actions))
        predict = lambda t, noisy: self.denoiser(feats, t, noisy, state)  # noqa: E731
        return self.action_head.loss(predict, self.action_norm.normalize(actions), generator).mean()

    @torch.no_grad()
    def sample(self, obs, task, generator) -> torch.Tensor:
        feats, state = self.inputs(obs, task)
        predict = lambda t, noisy: self.denoiser(feats, t, noisy, state)  # noqa: E731
        x = self.action_head.sample(predict, obs.shape[0], (self.cfg.chunk, self.cfg.action_dim), generator,
                                    obs.device)
        return self.action_norm.unnormalize(x.clamp(-1, 1))


def train_policy(demos, num_tasks, args, make_model=None) -> StatePolicy:
    """``make_model(cfg, obs, actions)`` builds the policy (default: the state policy with min-max inputs)."""
    obs = torch.from_numpy(np.concatenate([d["obs"] for d in demos]))
    actions = torch.from_numpy(np.concatenate([d["actions"] for d in demos]))
    task = torch.cat([torch.full((len(d["actions"]),), d["task"]) for d in demos])
    chunk_rows, early, offset = [], [], 0
    for d in demos:
        n = len(d["actions"])
        chunk_rows.append(offset + np.minimum(np.arange(n)[:, None] + np.arange(args.chunk)[None], n - 1))
        early.append(offset + np.arange(min(n, 12)))
        offset += n
    chunk_rows, early = torch.from_numpy(np.concatenate(chunk_rows)), torch.from_numpy(np.concatenate(early))
    cfg = PolicyConfig(profile="custom", chunk=args.chunk, action_dim=4, state_dim=4, head=args.head,
                       prediction=args.prediction, flow_steps=args.flow_steps, flow_time=args.flow_time,
                       regression_loss=args.regression_loss, mlp_width=args.mlp_width, noise_samples=args.noise_samples)
    model = (make_model(cfg, obs, actions) if make_model is not None else
             StatePolicy(cfg, obs.shape[1], num_tasks, MinMax.fit(obs, "obs"), MinMax.fit(actions, "action")))
    # the demos' distinct gripper commands (the experts' are a few levels: -1, 0, 1), for --snap_gripper
    model.gripper_levels = torch.unique(actions[:, 3])
    ema = copy.deepcopy(model) if args.ema > 0 else None
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=0.0)
    warmup = min(500, args.steps // 10)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: warmup_cosine(s, args.steps, warmup, 1e-6 / args.lr))
    num_early = round(args.batch * 0.25)
    model.train()
    for step in tqdm(range(args.steps), desc="train (state)", mininterval=10):
        g = torch.Generator().manual_seed(args.seed * 1_000_003 + step * 131)
        idx = torch.randint(0, len(actions), (args.batch,), generator=g)
        idx[:num_early] = early[torch.randint(0, len(early), (num_early,), generator=g)]
        loss = model.loss(obs[idx], task[idx], actions[chunk_rows[idx]], g, args.noise_samples)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if ema is not None:
            update_ema(ema, model, ema_decay(step, args.ema, args.ema_power))
    return (ema if ema is not None else model).eval()


def privileged(steps: list[tuple[dict, dict]]) -> torch.Tensor:
    return torch.from_numpy(np.stack([info["expert_obs"] for _, info in steps]).astype(np.float32))


def episode_seeds(namespace: str):
    """(seed, task key, episode) -> the reset seed. ``evaluation``: ``robomutual eval``'s episodes (what the ladder's
    tables and the quickstart report); ``validation``: a namespace of its own, disjoint from the demos' and the
    evaluation's, on which a choice between recipes (the quickstart's head) is made without seeing evaluation
    episodes."""
    if namespace == "evaluation":
        return eval_seed
    return lambda seed, key, episode: episode_seed(seed, f"validate:{key}", episode)


def evaluate(model: StatePolicy, specs, args, observe=privileged, render: bool = False,
             namespace: str = "evaluation") -> dict:
    """Each task's episodes in lockstep; ``observe([(observation, info), ...]) -> (B, obs_dim)`` is what the policy
    sees, called only for the environments whose chunk is used up (and only those steps render their cameras)."""
    seed_of = episode_seeds(namespace)
    g = torch.Generator().manual_seed(args.seed + 7)
    tasks, success = [], []
    for task_id, spec in enumerate(tqdm(specs, desc="evaluate", mininterval=10)):
        envs = [MetaWorldTaskEnv(spec, render_images=render, max_steps=args.max_steps) for _ in range(args.episodes)]
        obs = [env.reset(seed=seed_of(args.seed, spec.key, ep)) for ep, env in enumerate(envs)]
        done, won = np.zeros(len(envs), bool), np.zeros(len(envs), bool)
        queue: list[list[np.ndarray]] = [[] for _ in envs]
        for _ in range(args.max_steps):
            need = [i for i in range(len(envs)) if not done[i] and not queue[i]]
            if need:
                chunks = model.sample(observe([obs[i] for i in need]), torch.full((len(need),), task_id), g).numpy()
                if args.snap_gripper and len(model.gripper_levels) > 3:
                    raise SystemExit(f"--snap_gripper: the demos have {len(model.gripper_levels)} gripper levels, "
                                     "not a few discrete ones; leave the flag out")
                if args.snap_gripper:
                    levels = model.gripper_levels.numpy()
                    chunks[..., 3] = levels[np.abs(chunks[..., 3:4] - levels).argmin(-1)]
                for i, c in zip(need, chunks, strict=True):
                    queue[i] = list(c[:args.execute])
            for i, env in enumerate(envs):
                if done[i]:
                    continue
                env.render_images = render and len(queue[i]) == 1  # the next observation is the one predicted from
                observation, _, terminated, truncated, info = env.step(queue[i].pop(0))
                obs[i] = (observation, info)
                if info["is_success"]:
                    won[i] = done[i] = True
                elif terminated or truncated:
                    done[i] = True
            if done.all():
                break
        for env in envs:
            env.close()
        tasks += [task_id] * len(envs)
        success += won.tolist()
    tasks, success = np.array(tasks), np.array(success)
    per_task = {spec.name: 100.0 * float(success[np.array(tasks) == t].mean()) for t, spec in enumerate(specs)}
    k, n = int(success.sum()), len(success)
    low, high = wilson_interval(k, n)
    return {"pc_success": 100.0 * k / n, "ci95": [100 * low, 100 * high], "n": n, "per_task": per_task}


def common_parser(doc: str) -> argparse.ArgumentParser:
    """The options every ladder rung benchmark shares: the policy's budget and the evaluation protocol."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--name", required=True)
    p.add_argument("--suite", default="ambiguous")
    p.add_argument("--tasks", default=None,
                   help="comma-separated tasks of the suite to train and evaluate alone (default: all; the one-hot "
                        "then has only these)")
    p.add_argument("--demos", type=int, default=50, help="per task (the quickstart's num_demos)")
    p.add_argument("--steps", type=int, default=2500, help="the quickstart's policy steps")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--noise_samples", type=int, default=1, help="noise draws per observation in a batch")
    p.add_argument("--chunk", type=int, default=6)
    p.add_argument("--head", default="ddpm", help="the action head (PolicyConfig.head): ddpm | flow | regression")
    p.add_argument("--prediction", default="epsilon", help="ddpm head: epsilon | sample (x0) | v_prediction")
    p.add_argument("--flow_steps", type=int, default=10, help="flow head: Euler steps when acting")
    p.add_argument("--flow_time", default="uniform", help="flow head: uniform | beta noise levels in training")
    p.add_argument("--regression_loss", default="mse", help="regression head: mse | l1")
    p.add_argument("--mlp_width", type=int, default=256, help="width of the residual MLP")
    p.add_argument("--execute", type=int, default=0, help="steps executed per chunk (0: the whole chunk)")
    p.add_argument("--ema", type=float, default=0.0, help="EMA decay of the evaluated weights (0: off)")
    p.add_argument("--snap_gripper", action="store_true",
                   help="snap the gripper command to the nearest of the demos' levels (when they have <= 3)")
    p.add_argument("--ema_power", type=float, default=0.0, help="EMA warm-up power (0: fixed decay --ema)")
    p.add_argument("--episodes", type=int, default=20, help="per task")
    p.add_argument("--max_steps", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes_from", default="evaluation",
                   help="comma-separated seed namespaces to evaluate on, each reported: evaluation (robomutual eval's "
                        "episodes) | validation (disjoint from them: where a choice between recipes is made)")
    return p


def select_tasks(args: argparse.Namespace) -> list:
    """The suite's tasks, or the --tasks among them (refusing a name the suite lacks)."""
    specs = list(suite_tasks(args.suite))
    if args.tasks is None:
        return specs
    wanted = args.tasks.split(",")
    unknown = sorted(set(wanted) - {s.name for s in specs})
    if unknown:
        raise SystemExit(f"--tasks: {unknown} are not tasks of {args.suite} ({', '.join(s.name for s in specs)})")
    return [s for s in specs if s.name in wanted]


def parse(p: argparse.ArgumentParser) -> argparse.Namespace:
    args = p.parse_args()
    args.execute = args.execute or args.chunk
    args.episodes_from = args.episodes_from.split(",")
    if not set(args.episodes_from) <= {"evaluation", "validation"}:
        p.error(f"--episodes_from={','.join(args.episodes_from)}: each must be evaluation or validation")
    if args.ema_power > 0 and args.ema == 0:
        p.error("--ema_power needs --ema > 0 (the largest decay)")
    if not 1 <= args.execute <= args.chunk:
        p.error(f"--execute={args.execute} must be in [1, --chunk={args.chunk}]")
    configure_threads(2)
    torch.manual_seed(args.seed)
    return args


def record(result: dict, path: Path) -> None:
    print(json.dumps(result), flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(json.dumps(result) + "\n")


HEAD_FLAGS = ("head", "prediction", "regression_loss", "flow_time", "mlp_width", "noise_samples")


def choose(results: Path, names: list[str]) -> dict:
    """The rule that picks among finished runs (the quickstart's head): the highest success on VALIDATION episodes,
    the shorter training on a tie; evaluation episodes are never read. Returns the chosen run's validation record."""
    runs = [json.loads(line) for line in results.read_text().splitlines()]
    found = {r["name"]: r for r in runs if r.get("episodes_from") == "validation" and r["name"] in names}
    missing = sorted(set(names) - set(found))
    if missing:
        raise SystemExit(f"--choose: no validation result for {missing} in {results} (run them with "
                         f"--episodes_from validation)")
    return max(found.values(), key=lambda r: (r["pc_success"], -r["seconds"]["train"]))


def main() -> None:
    p = common_parser(__doc__)
    p.add_argument("--results", type=Path, default=Path("outputs/benchmarks/ladder_state/results.jsonl"))
    p.add_argument("--choose", default=None,
                   help="comma-separated run names already in --results: print the one with the highest validation "
                        "success (the shorter training on a tie) and exit; --name is then only a label")
    args = parse(p)
    if args.choose:
        chosen = choose(args.results, args.choose.split(","))
        print(f"chosen: {chosen['name']} ({chosen['pc_success']:.1f}% on validation episodes; "
              f"head flags: {json.dumps({k: chosen['args'][k] for k in HEAD_FLAGS})})")
        return
    specs = select_tasks(args)
    start = time.perf_counter()
    demos = expert_demos(specs, args.demos, args.seed)
    t_demos = time.perf_counter() - start
    model = train_policy(demos, len(specs), args)
    t_train = time.perf_counter() - start - t_demos
    for namespace in args.episodes_from:
        t_eval = time.perf_counter()
        result = {"name": args.name, "episodes_from": namespace, **evaluate(model, specs, args, namespace=namespace),
                  "seconds": {"demos": round(t_demos), "train": round(t_train),
                              "eval": round(time.perf_counter() - t_eval)},
                  "args": {k: str(v) for k, v in vars(args).items()}}
        record(result, args.results)


if __name__ == "__main__":
    main()
