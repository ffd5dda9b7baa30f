"""Policy: FiLM starts goal-blind, overfitting works, save/load/resume are exact, DDP runs, errors are clear."""

from __future__ import annotations

import json
import os

import h5py
import numpy as np
import pytest
import torch

import robomutual.policy.train as train_module
from robomutual.data.embeddings import EmbeddingSet
from robomutual.errors import IncompatibleError, InputError
from robomutual.policy import Policy, TextPrompt, VisualPrompt
from robomutual.policy.checkpoint import load_policy
from robomutual.policy.data import ChunkDataset
from robomutual.policy.diffusion import vp_betas
from robomutual.policy.train import TrainConfig, build_policy, train
from robomutual.training import ema_decay
from tests.conftest import run_killed_after_checkpoint, tiny_policy_config


def _train_cfg(tiny_data, out, **kw):
    args = dict(dataset=str(tiny_data["episodes"]), embeddings=str(tiny_data["embeddings"]),
                encoder_dir=str(tiny_data["encoder"]), policy=tiny_policy_config(), steps=4, batch_size=8,
                warmup_steps=1, log_every=1, save_every=2, output_dir=out, progress=False, threads=1)
    args.update(kw)
    return TrainConfig(**args)


def _data(tiny_data, chunk=4):
    return ChunkDataset.load(tiny_data["episodes"], EmbeddingSet.load(tiny_data["embeddings"]), chunk, 32)


def test_vp_schedule_matches_formula():
    betas = vp_betas(25, 0.1, 10.0)
    t = 25
    assert betas[-1] == pytest.approx(1 - np.exp(-0.1 / 25 - 0.5 * 9.9 * (2 * t - 1) / 25**2))
    assert np.all(np.diff(betas) > 0) and 0 < betas[0] < betas[-1] < 1


def test_chunks_pad_with_the_last_action(tiny_data):
    data = _data(tiny_data, chunk=6)
    with h5py.File(tiny_data["episodes"] / "slide-left_demo.hdf5", "r") as f:
        actions = torch.from_numpy(f["data/demo_0/actions"][:])
    last_row = 7  # demo_0 of the first file has 8 steps
    chunk = data.actions[data.chunk_index[last_row - 1]]
    torch.testing.assert_close(chunk, actions[[6, 7, 7, 7, 7, 7]])


def test_task_goal_pairing_draws_goals_of_the_frames_task_from_every_demo_of_it(tiny_data):
    data = _data(tiny_data)
    rows = torch.arange(len(data)).repeat(40)
    own = data.batch(rows, "visual")
    paired = data.batch(rows, "visual", generator=torch.Generator().manual_seed(0), goal_pairing="task")
    # each goal is the visual goal of some demo: find which, and check it is a demo of the frame's task
    goals = data.embeddings.visual[data.demo_goal_row]  # (num_demos, D)
    source = (paired["goal"][:, None] - goals[None]).abs().sum(-1).argmin(1)
    tasks = np.array(data.demo_task)
    assert (tasks[source.numpy()] == tasks[data.frame_demo[rows].numpy()]).all()
    frame_demo = data.frame_demo[rows].numpy()
    for demo in range(len(tasks)):  # a demo's frames get every demo of its task, not only their own
        drawn = set(source[frame_demo == demo].tolist())
        assert drawn == set(np.flatnonzero(tasks == tasks[demo]).tolist()), (demo, drawn)
    torch.testing.assert_close(own["goal"], goals[data.frame_demo[rows]])  # own pairing: the frame's demo
    for key in ("state", "actions", "agent", "wrist"):  # only the goal changes
        assert torch.equal(own[key], paired[key])
    text = data.batch(rows[:8], "text", goal_pairing="task")  # a text goal is the frame's own instruction
    torch.testing.assert_close(text["goal"], data.goal_embeddings(data.frame_demo[rows[:8]], "text"))
    with pytest.raises(InputError, match="goal_pairing='sibling'"):
        data.batch(rows[:2], "visual", goal_pairing="sibling")


def test_film_at_initialisation_ignores_the_goal(tiny_data):
    torch.manual_seed(0)
    data = _data(tiny_data)
    model = build_policy(_train_cfg(tiny_data, None), data).eval()
    batch = data.batch(torch.arange(4), "visual")
    agent, wrist = model.prepare_images(batch["agent"]), model.prepare_images(batch["wrist"])
    g1, g2 = torch.nn.functional.normalize(torch.randn(2, 4, model.reducer.output_dim), dim=-1)
    assert torch.equal(model.features(agent, wrist, g1), model.features(agent, wrist, g2))
    with torch.no_grad():  # once FiLM has weights, the goal changes the features
        model.agent_encoder.films[0].net[-1].weight.normal_()
    assert not torch.equal(model.features(agent, wrist, g1), model.features(agent, wrist, g2))


def test_overfitting_one_batch_drops_the_loss_tenfold(tiny_data):
    torch.manual_seed(0)
    data = _data(tiny_data)
    model = build_policy(_train_cfg(tiny_data, None, policy=tiny_policy_config(dropout=0.0)), data).train()
    batch = data.batch(torch.arange(0, 48, 6), "visual")
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(150):
        loss = model.compute_loss(batch, generator=torch.Generator().manual_seed(0))  # same noise and t each time
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert min(losses[-10:]) < losses[0] / 10, (losses[0], losses[-10:])


def test_train_save_load_gives_identical_actions(tiny_data, tmp_path):
    run = train(_train_cfg(tiny_data, tmp_path / "run"))
    ckpt = run / "checkpoints" / "last"
    assert {"config.json", "model.safetensors", "gap_stats.safetensors", "gap_config.json",
            "normalization.safetensors", "training_state"} <= {p.name for p in ckpt.iterdir()}
    obs = {"agentview": np.full((32, 32, 3), 90, np.uint8), "wrist": np.full((32, 32, 3), 30, np.uint8),
           "state": np.zeros(4, np.float32)}
    first, last = np.zeros((32, 32, 3), np.uint8), np.full((32, 32, 3), 255, np.uint8)
    for prompt in (TextPrompt("move the square to the left"), VisualPrompt(first, last)):
        a, b = Policy.from_pretrained(ckpt, seed=3), Policy.from_pretrained(ckpt, seed=3)
        acts_a = [a.select_action(obs, prompt) for _ in range(3)]
        acts_b = [b.select_action(obs, prompt) for _ in range(3)]
        np.testing.assert_array_equal(np.stack(acts_a), np.stack(acts_b))
        assert acts_a[0].shape == (4,)
    history = [json.loads(x) for x in (run / "history.jsonl").read_text().splitlines()]
    assert [h["step"] for h in history] == [1, 2, 3, 4]


def test_resume_matches_an_uninterrupted_run(tiny_data, tmp_path, monkeypatch):
    straight = train(_train_cfg(tiny_data, tmp_path / "straight"))
    run_killed_after_checkpoint(lambda: train(_train_cfg(tiny_data, tmp_path / "killed")), train_module, monkeypatch,
                                step=2)
    resumed = train(_train_cfg(tiny_data, tmp_path / "resumed", resume=str(tmp_path / "killed")))
    a = load_policy(straight / "checkpoints" / "last")[0].state_dict()
    b = load_policy(resumed / "checkpoints" / "last")[0].state_dict()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def _ddp_train(rank: int, world: int, port: int, cfg: TrainConfig) -> None:
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    train(cfg)
    torch.distributed.destroy_process_group()


def test_two_process_gloo_training_runs(tiny_data, tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = _train_cfg(tiny_data, tmp_path / "ddp", steps=2, save_every=2)
    torch.multiprocessing.spawn(_ddp_train, args=(2, port, cfg), nprocs=2)
    _, meta = load_policy(tmp_path / "ddp" / "checkpoints" / "last")
    assert meta["step"] == 2


def test_errors_are_clear(tiny_data, tmp_path):
    run = train(_train_cfg(tiny_data, tmp_path / "run", steps=1, save_every=1))
    ckpt = run / "checkpoints" / "last"
    policy = Policy.from_pretrained(ckpt)
    with pytest.raises(InputError, match="observation lacks 'wrist'"):
        policy.select_action({"agentview": np.zeros((32, 32, 3), np.uint8), "state": np.zeros(4)}, TextPrompt("go"))
    with pytest.raises(InputError, match=r"uint8 \(B, H, W, 3\)"):
        policy.select_action({"agentview": np.zeros((32, 32), np.uint8), "wrist": np.zeros((32, 32, 3), np.uint8),
                              "state": np.zeros(4)}, TextPrompt("go"))
    with pytest.raises(InputError, match="TextPrompt or a VisualPrompt"):
        policy.select_action({"agentview": np.zeros((32, 32, 3), np.uint8), "wrist": np.zeros((32, 32, 3), np.uint8),
                              "state": np.zeros(4)}, "open the drawer")
    meta = json.loads((ckpt / "config.json").read_text())
    meta["encoder"]["checksum"] = "0123456789abcdef"
    (ckpt / "config.json").write_text(json.dumps(meta))
    with pytest.raises(IncompatibleError):
        load_policy(ckpt)
    (ckpt / "gap_stats.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match=r"gap_stats\.safetensors is missing"):
        load_policy(ckpt)
    with pytest.raises(InputError, match="--dataset and --embeddings are required"):
        train(TrainConfig(output_dir=tmp_path / "x"))


def test_ema_checkpoint_serves_averaged_weights_and_live_batchnorm_stats(tiny_data, tmp_path):
    run = train(_train_cfg(tiny_data, tmp_path / "ema", steps=3, save_every=3, ema=0.5))
    served = load_policy(run / "checkpoints" / "last")[0].state_dict()
    raw = torch.load(run / "checkpoints" / "last" / "training_state" / "state.pt", weights_only=True)["raw_model"]
    bn = "agent_encoder.stem.1.running_mean"
    assert torch.equal(served[bn], raw[bn])  # running statistics follow the trained model
    weight = "agent_encoder.stem.0.weight"
    assert not torch.equal(served[weight], raw[weight])  # parameters are averaged


def test_ema_warmup_follows_diffusion_policy_formula_and_cap():
    for step in (0, 1, 10, 1000, 10**6):
        assert ema_decay(step, 0.9999, 0.75) == pytest.approx(min(0.9999, 1 - (1 + step) ** -0.75))
    assert ema_decay(0, 0.999, 0.75) == 0.0  # the first update copies the weights
    assert ema_decay(10**9, 0.999, 0.75) == 0.999  # capped at the largest decay
    assert ema_decay(5, 0.9, 0.0) == 0.9  # no warm-up: the fixed decay


def test_ema_warmup_starts_from_the_trained_weights_not_the_init(tiny_data, tmp_path):
    """With warm-up the first EMA update has decay 0, so after one step the served weights are the trained ones;
    a fixed decay keeps 90% of the random init instead."""
    served = {}
    for power in (0.75, 0.0):
        run = train(_train_cfg(tiny_data, tmp_path / f"ema{power}", steps=1, save_every=1, ema=0.9, ema_power=power))
        weights = load_policy(run / "checkpoints" / "last")[0].state_dict()
        raw = torch.load(run / "checkpoints" / "last" / "training_state" / "state.pt", weights_only=True)["raw_model"]
        served[power] = torch.equal(weights["agent_encoder.stem.0.weight"], raw["agent_encoder.stem.0.weight"])
    assert served == {0.75: True, 0.0: False}


def test_ema_power_needs_an_ema(tiny_data, tmp_path):
    with pytest.raises(InputError, match="ema_power"):
        _train_cfg(tiny_data, tmp_path, ema_power=0.75)


def test_overfit_policy_follows_its_goal(tiny_data):
    """Two samples with the same images and state but different goals and actions: after overfitting, sampling
    with each goal gives that goal's actions (a policy that ignored its goal could only average them)."""
    torch.manual_seed(0)
    data = _data(tiny_data)
    cfg = tiny_policy_config(dropout=0.0, backbone="convnet", goal_proj_dim=32, goal_to_denoiser=True,
                             conv_widths=(8, 16))
    model = build_policy(_train_cfg(tiny_data, None, policy=cfg), data).train()
    copies = 16  # each sample repeated, so that every step averages over several noise draws
    base = data.batch(torch.zeros(2 * copies, dtype=torch.long), "visual")
    goals = torch.nn.functional.normalize(torch.randn(2, model.reducer.output_dim), dim=-1)
    low, high = model.action_norm.low[0], model.action_norm.high[0]  # the tiny demos move along x only
    targets = torch.zeros(2, 4, model.cfg.action_dim)
    targets[0, :, 0], targets[1, :, 0] = low + 0.2 * (high - low), low + 0.8 * (high - low)
    batch = {**base, "actions": targets.repeat_interleave(copies, 0)}
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    for step in range(250):
        loss = model.per_sample_loss(batch, torch.Generator().manual_seed(step),
                                     goal=goals.repeat_interleave(copies, 0)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    chunks = model.sample_chunk(base["agent"][:2], base["wrist"][:2], base["state"][:2], goals, sampler="ddpm",
                                generator=torch.Generator().manual_seed(1))
    err_own = (chunks[..., 0] - targets[..., 0]).abs().mean(dim=1)
    err_swapped = (chunks[..., 0] - targets.flip(0)[..., 0]).abs().mean(dim=1)
    assert bool((err_own < 0.3 * err_swapped).all()), (err_own, err_swapped)


def test_goal_dropout_trains_a_null_goal_and_blind_uses_it(tiny_data):
    torch.manual_seed(0)
    data = _data(tiny_data)
    model = build_policy(_train_cfg(tiny_data, None, policy=tiny_policy_config(goal_dropout=0.5)), data).train()
    goal = torch.nn.functional.normalize(torch.randn(64, model.reducer.output_dim), dim=-1)
    dropped = model.drop_goals(goal, torch.Generator().manual_seed(0))
    is_null = (dropped == model.null_goal[None]).all(dim=1)
    assert 15 < int(is_null.sum()) < 49 and torch.equal(dropped[~is_null], goal[~is_null])
    assert torch.equal(model.eval().drop_goals(goal), goal)  # never at inference
    torch.testing.assert_close(model.blind_goal(2), model.null_goal.detach()[None].expand(2, -1))
    plain = build_policy(_train_cfg(tiny_data, None, policy=tiny_policy_config()), data)
    assert plain.null_goal is None and torch.equal(plain.blind_goal(1), torch.zeros(1, plain.reducer.output_dim))


def test_goal_check_finds_siblings_and_logs_a_gap(tiny_data, tmp_path):
    from robomutual.policy.goal_check import sibling_tasks

    data = _data(tiny_data)
    siblings = sibling_tasks(data)
    assert set(siblings) == set(data.demo_task) and all(siblings[t] != t for t in siblings)
    run = train(_train_cfg(tiny_data, tmp_path / "run", goal_check_every=2, early_fraction=0.5, early_frames=3))
    records = [json.loads(line) for line in (run / "history.jsonl").read_text().splitlines()]
    checked = [r for r in records if "goal_check/gap" in r]
    assert [r["step"] for r in checked] == [2, 4]
    for r in checked:
        assert r["goal_check/gap"] == pytest.approx(r["goal_check/sibling"] - r["goal_check/own"])
        assert "goal_check/task" in r and "goal_check/null" not in r  # no goal dropout in this config


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_one_generator_per_row_makes_rows_independent_of_their_batch(tiny_data, sampler):
    torch.manual_seed(0)
    data = _data(tiny_data)
    model = build_policy(_train_cfg(tiny_data, None), data).eval()
    batch = data.batch(torch.arange(0, 24, 8), "visual")
    goal = model.goal_vectors(batch["goal"], "visual")

    def chunk(rows, seeds):
        return model.sample_chunk(batch["agent"][rows], batch["wrist"][rows], batch["state"][rows], goal[rows],
                                  sampler=sampler, generator=[torch.Generator().manual_seed(s) for s in seeds])

    together = chunk([0, 1, 2], [5, 6, 7])
    for i, seed in enumerate([5, 6, 7]):
        torch.testing.assert_close(together[i], chunk([i], [seed])[0], atol=1e-5, rtol=1e-5)
    # a list of one generator is the generator itself, bit for bit
    single = model.sample_chunk(batch["agent"][:1], batch["wrist"][:1], batch["state"][:1], goal[:1],
                                sampler=sampler, generator=torch.Generator().manual_seed(5))
    assert torch.equal(single, chunk([0], [5]))
    with pytest.raises(InputError, match="one per row"):
        chunk([0, 1], [5])


def test_a_profile_fills_only_the_fields_the_caller_left_unset():
    import draccus

    from robomutual.policy.configuration import PROFILES, PolicyConfig

    assert PolicyConfig().goal_dropout == PROFILES["cpu"]["goal_dropout"] == 0.1
    assert PolicyConfig(goal_dropout=0.0).goal_dropout == 0.0  # an ablation through a profile field happens
    assert PolicyConfig(profile="paper", image_size=96).image_size == 96
    assert PolicyConfig(profile="paper").image_size == 128
    cfg = draccus.parse(TrainConfig, args=["--dataset=x", "--embeddings=y", "--policy.goal_dropout=0",
                                           "--policy.goal_proj_dim=0"])
    assert (cfg.policy.goal_dropout, cfg.policy.goal_proj_dim, cfg.policy.backbone) == (0.0, 0, "convnet")


def test_noise_samples_average_k_draws_per_observation(tiny_data):
    """noise_samples=K gives each observation the mean loss of K (noise, t) draws: the same numbers as the batch
    with every row repeated K times and one draw each (eval mode: no dropout, BatchNorm on running statistics)."""
    torch.manual_seed(0)
    data = _data(tiny_data)
    k = 3
    model = build_policy(_train_cfg(tiny_data, None, policy=tiny_policy_config(noise_samples=k)), data).eval()
    batch = data.batch(torch.arange(0, 40, 8), "visual")
    goal = model.goal_vectors(batch["goal"], "visual")
    pooled = model.per_sample_loss(batch, torch.Generator().manual_seed(5), goal=goal)
    assert pooled.shape == (5,)
    model.cfg.noise_samples = 1
    repeated = {key: v.repeat_interleave(k, 0) for key, v in batch.items()}
    each = model.per_sample_loss(repeated, torch.Generator().manual_seed(5), goal=goal.repeat_interleave(k, 0))
    torch.testing.assert_close(pooled, each.view(5, k).mean(1))
    assert not torch.allclose(each.view(5, k)[:, 0], each.view(5, k)[:, 1])  # the K draws differ


def test_noise_samples_must_be_positive():
    with pytest.raises(InputError, match="noise_samples=0"):
        tiny_policy_config(noise_samples=0)


def test_single_view_policy_trains_acts_and_refuses_two_view_data_without_the_flag(tmp_path):
    """A dataset with one camera: refused with a pointer to --keys.wrist=none; with it, a policy without a wrist
    encoder that trains, records its keys, and acts from the agent view alone (a wrist image changes nothing)."""
    from robomutual.data.keys import DataKeys
    from robomutual.embed import embed_dataset
    from robomutual.encoders import EncoderConfig, MultimodalEncoder
    from robomutual.policy.checkpoint import meta_keys
    from tests.conftest import write_square_episodes

    write_square_episodes(tmp_path / "one_camera", num_tasks=2, demos=3, length=8, size=32, wrist=False)
    torch.manual_seed(0)
    encoder = MultimodalEncoder(EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)).eval()
    encoder.save(tmp_path / "encoder")
    embed_dataset(encoder, tmp_path / "one_camera").save(tmp_path / "emb.safetensors")
    data = {"episodes": tmp_path / "one_camera", "embeddings": tmp_path / "emb.safetensors",
            "encoder": tmp_path / "encoder"}
    with pytest.raises(InputError, match=r"--keys\.wrist=none"):
        train(_train_cfg(data, tmp_path / "refused"))
    single = DataKeys(wrist="none")
    run = train(_train_cfg(data, tmp_path / "run", keys=single))
    ckpt = run / "checkpoints" / "last"
    assert meta_keys(ckpt) == single
    model, _ = load_policy(ckpt)
    assert model.wrist_encoder is None and not model.cfg.wrist_view
    obs = {"agentview": np.full((32, 32, 3), 90, np.uint8), "state": np.zeros(4, np.float32)}
    prompt = TextPrompt("move the square to the left")
    assert Policy.from_pretrained(ckpt, seed=1).select_action(obs, prompt).shape == (4,)  # no wrist image needed
    # served: the engine warms up on a batch of two, then answers a batch of two requests that send no wrist image
    from robomutual.serving.batcher import Job
    from robomutual.serving.engine import PolicyEngine
    from robomutual.serving.protocol import build_request, parse_request
    from robomutual.serving.wire import packb, unpackb

    engine = PolicyEngine(ckpt, seed=0, threads=1)
    engine.load()
    assert not engine.wrist_view and list(engine.metadata()["observation"]["cameras"]) == ["observation/image"]
    jobs = [Job(engine.new_session(), parse_request(unpackb(packb(build_request(obs, "move the square to the left"))),
                                                   engine.state_dim, engine.wrist_view)) for _ in range(2)]
    results = engine.run_batch(jobs)
    assert all(r.actions.shape == (4, 4) for r in results), results
