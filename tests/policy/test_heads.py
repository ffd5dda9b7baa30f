"""Action heads: each loss targets what its formula says, oracle predictions sample the target exactly, the
diffusion and flow heads keep both modes of bimodal data while regression averages them, and the policy honours
the configured head from training to a saved checkpoint."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robomutual.errors import InputError
from robomutual.policy import Policy, TextPrompt
from robomutual.policy.checkpoint import load_policy
from robomutual.policy.configuration import PolicyConfig
from robomutual.policy.diffusion import vp_betas
from robomutual.policy.heads import DiffusionHead, FlowHead, RegressionHead, make_head
from robomutual.policy.networks import ResidualMLPDenoiser
from robomutual.policy.train import TrainConfig, train
from tests.conftest import tiny_policy_config

SHAPE = (3, 2)  # chunk, action dim


def _cfg(**kw) -> PolicyConfig:
    return PolicyConfig(profile="custom", chunk=SHAPE[0], action_dim=SHAPE[1], **kw)


def _alpha_bar(t: torch.Tensor) -> torch.Tensor:
    """The VP schedule's cumulative alpha, from vp_betas (independent of diffusers)."""
    alphas = torch.from_numpy(np.cumprod(1 - vp_betas(25, 0.1, 10.0))).float()
    return alphas[t].view(-1, 1, 1)


@pytest.mark.parametrize("prediction", ["epsilon", "sample", "v_prediction"])
def test_a_prediction_that_inverts_the_noising_has_zero_diffusion_loss(prediction):
    """The network that returns exactly the head's target (recomputed from x_t and x0 by the DDPM formulas, not by
    diffusers) scores zero: the loss targets noise, x0 or v as named."""
    x0 = torch.rand(16, *SHAPE) * 2 - 1
    head = DiffusionHead(_cfg(prediction=prediction))

    def oracle(t, noisy):
        ab = _alpha_bar(t)
        eps = (noisy - ab.sqrt() * x0) / (1 - ab).sqrt()
        return {"epsilon": eps, "sample": x0, "v_prediction": ab.sqrt() * eps - (1 - ab).sqrt() * x0}[prediction]

    loss = head.loss(oracle, x0, torch.Generator().manual_seed(0))
    assert loss.shape == (16,)
    assert float(loss.max()) < 1e-9
    # and a wrong target is not zero
    assert float(head.loss(lambda t, noisy: torch.zeros_like(noisy), x0, torch.Generator().manual_seed(0)).mean()) > 1e-3


def test_flow_loss_targets_the_velocity_noise_minus_x0():
    x0 = torch.rand(16, *SHAPE) * 2 - 1
    for flow_time in ("uniform", "beta"):
        head = FlowHead(_cfg(head="flow", flow_time=flow_time))
        seen = []

        def oracle(t, noisy):
            s = (t / 25.0).view(-1, 1, 1)  # the time input is s * diffusion_steps
            seen.append(s.flatten())  # noqa: B023 (called before the loop moves on)
            return (noisy - x0) / s  # (x_s - x0) / s = noise - x0 on the straight path x_s = (1 - s) x0 + s noise

        assert float(head.loss(oracle, x0, torch.Generator().manual_seed(1)).max()) < 1e-8
        assert 0 < float(seen[0].min()) and float(seen[0].max()) <= 1
    # Beta(1.5, 1) puts more levels above 0.5 than uniform: P(s > 0.5) = 1 - 0.5^1.5 = 0.646
    levels = FlowHead(_cfg(head="flow", flow_time="beta")).draw_levels(20000, torch.Generator().manual_seed(2),
                                                                        torch.device("cpu"))
    assert abs(float((levels > 0.5).float().mean()) - (1 - 0.5 ** 1.5)) < 0.015


def test_regression_loss_is_mse_or_l1_of_the_chunk():
    x0, pred = torch.rand(8, *SHAPE), torch.rand(8, *SHAPE)
    mse = RegressionHead(_cfg(head="regression")).loss(lambda t, noisy: pred, x0)
    l1 = RegressionHead(_cfg(head="regression", regression_loss="l1")).loss(lambda t, noisy: pred, x0)
    torch.testing.assert_close(mse, (pred - x0).pow(2).mean((1, 2)))
    torch.testing.assert_close(l1, (pred - x0).abs().mean((1, 2)))


@pytest.mark.parametrize("cfg", [_cfg(prediction="sample"), _cfg(prediction="sample", sampler="ddim"),
                                 _cfg(head="flow", flow_steps=4)], ids=["ddpm_x0", "ddim_x0", "flow"])
def test_an_oracle_network_samples_the_target_exactly(cfg):
    """An x0 predictor that always says x* ends DDPM / DDIM at x*; the exact straight-line velocity toward x* ends
    flow's Euler steps at x*, whatever the noise it starts from."""
    target = torch.rand(5, *SHAPE) * 1.6 - 0.8
    head = make_head(cfg)
    if cfg.head == "flow":
        def oracle(t, x):
            s = (t / 25.0).view(-1, 1, 1)
            return (x - target) / s
    else:
        def oracle(t, x):
            return target
    out = head.sample(oracle, 5, SHAPE, torch.Generator().manual_seed(3), torch.device("cpu"))
    torch.testing.assert_close(out, target, atol=1e-5, rtol=1e-5)


def test_flow_rows_with_their_own_generators_do_not_depend_on_their_batch():
    head, net = FlowHead(_cfg(head="flow")), ResidualMLPDenoiser(_cfg(head="flow"), 7).eval()
    feats, state = torch.randn(3, 7), torch.randn(3, 4)

    def sample(rows, seeds):
        def predict(t, x):
            return net(feats[rows], t, x, state[rows])
        return head.sample(predict, len(rows), SHAPE, [torch.Generator().manual_seed(s) for s in seeds],
                           torch.device("cpu"))

    together = sample([0, 1, 2], [4, 5, 6])
    for i, seed in enumerate([4, 5, 6]):
        torch.testing.assert_close(together[i], sample([i], [seed])[0], atol=1e-5, rtol=1e-5)


def _fit_bimodal(cfg: PolicyConfig, steps: int = 600) -> torch.Tensor:
    """Trains a small network on chunks that are all +0.6 or all -0.6 (one coin flip per sample, the same input),
    then returns 400 sampled chunks."""
    torch.manual_seed(0)
    net = ResidualMLPDenoiser(cfg, 4, noisy_input=make_head(cfg).noisy_input)
    head, opt = make_head(cfg), torch.optim.Adam(net.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(0)
    feats, state = torch.ones(256, 4), torch.zeros(256, 4)
    for _ in range(steps):
        x0 = torch.where(torch.rand(256, 1, 1, generator=g) < 0.5, 0.6, -0.6).expand(-1, *SHAPE)
        loss = head.loss(lambda t, noisy: net(feats, t, noisy, state), x0, g).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        return head.sample(lambda t, x: net(feats[:1].expand(400, -1), t, x, state[:1].expand(400, -1)), 400, SHAPE,
                           torch.Generator().manual_seed(1), torch.device("cpu")).clamp(-1, 1)


@pytest.mark.parametrize("cfg", [_cfg(mlp_width=64, mlp_blocks=2, dropout=0.0),
                                 _cfg(mlp_width=64, mlp_blocks=2, dropout=0.0, prediction="sample"),
                                 _cfg(mlp_width=64, mlp_blocks=2, dropout=0.0, head="flow")],
                         ids=["ddpm_epsilon", "ddpm_x0", "flow"])
def test_diffusion_and_flow_heads_keep_both_modes(cfg):
    means = _fit_bimodal(cfg).mean((1, 2))
    near_up, near_down = (means - 0.6).abs() < 0.2, (means + 0.6).abs() < 0.2
    assert float((near_up | near_down).float().mean()) > 0.8  # samples land on a mode, not between
    assert 0.25 < float(near_up.float().mean()) < 0.75  # and on both


def test_regression_averages_the_modes():
    means = _fit_bimodal(_cfg(mlp_width=64, mlp_blocks=2, dropout=0.0, head="regression")).mean((1, 2))
    assert float(means.abs().max()) < 0.15  # every chunk near 0, the mean of +-0.6: neither mode


def test_settings_of_another_head_are_refused():
    with pytest.raises(InputError, match="regression head draws no noise"):
        PolicyConfig(profile="custom", head="regression", noise_samples=8)
    with pytest.raises(InputError, match="belong to the ddpm head"):
        PolicyConfig(profile="custom", head="flow", prediction="sample")
    with pytest.raises(InputError, match="belong to the ddpm head"):
        PolicyConfig(profile="custom", head="flow", sampler="ddim")
    with pytest.raises(InputError, match="head='mdn' is not one of"):
        PolicyConfig(profile="custom", head="mdn")
    with pytest.raises(InputError, match="prediction='x0' is not one of"):
        PolicyConfig(profile="custom", prediction="x0")
    # a config saved before heads existed loads as today's ddpm / epsilon head
    old = PolicyConfig(profile="custom").to_dict()
    for key in ("head", "prediction", "flow_steps", "flow_time", "regression_loss"):
        old.pop(key)
    loaded = PolicyConfig.from_dict(old)
    assert (loaded.head, loaded.prediction) == ("ddpm", "epsilon")


@pytest.mark.parametrize("head", [{"head": "flow", "flow_steps": 3}, {"head": "regression"},
                                  {"head": "ddpm", "prediction": "v_prediction", "sampler": "ddim", "ddim_steps": 2}],
                         ids=["flow", "regression", "ddim_v"])
def test_a_trained_policy_keeps_its_head_through_the_checkpoint(tiny_data, tmp_path, head):
    run = train(TrainConfig(dataset=str(tiny_data["episodes"]), embeddings=str(tiny_data["embeddings"]),
                            encoder_dir=str(tiny_data["encoder"]), policy=tiny_policy_config(**head), steps=2,
                            batch_size=8, warmup_steps=1, output_dir=tmp_path / "run", progress=False, threads=1))
    ckpt = run / "checkpoints" / "last"
    model, _ = load_policy(ckpt)
    assert {k: getattr(model.cfg, k) for k in head} == head
    assert type(model.head) is type(make_head(model.cfg))
    obs = {"agentview": np.full((32, 32, 3), 90, np.uint8), "wrist": np.full((32, 32, 3), 30, np.uint8),
           "state": np.zeros(4, np.float32)}
    a, b = (Policy.from_pretrained(ckpt, seed=3) for _ in range(2))
    acts = [np.stack([p.select_action(obs, TextPrompt("move the square to the left")) for _ in range(2)])
            for p in (a, b)]
    np.testing.assert_array_equal(*acts)
    if head["head"] != "ddpm":
        with pytest.raises(InputError, match="leave --sampler out"):
            Policy.from_pretrained(ckpt, sampler="ddim")


def test_resume_refuses_a_changed_head_instead_of_dropping_it(tiny_data, tmp_path):
    common = dict(dataset=str(tiny_data["episodes"]), embeddings=str(tiny_data["embeddings"]),
                  encoder_dir=str(tiny_data["encoder"]), steps=2, batch_size=8, warmup_steps=1, progress=False,
                  threads=1)
    run = train(TrainConfig(**common, policy=tiny_policy_config(head="regression"), output_dir=tmp_path / "run"))
    with pytest.raises(InputError, match=r"head='flow' \(the checkpoint's: 'regression'\)"):
        train(TrainConfig(**{**common, "steps": 4}, policy=tiny_policy_config(head="flow"), resume=str(run),
                          output_dir=tmp_path / "again"))
    # the same flags as the checkpoint's resume as before
    train(TrainConfig(**{**common, "steps": 4}, policy=tiny_policy_config(head="regression"), resume=str(run),
                      output_dir=tmp_path / "same"))
