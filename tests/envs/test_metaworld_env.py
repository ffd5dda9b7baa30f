"""Real MuJoCo at small image sizes: the scenes of every suite, shared start states, expert success."""

from __future__ import annotations

import numpy as np
import pytest

from robomutual.envs.demos import run_expert_episode
from robomutual.envs.metaworld_env import MetaWorldTaskEnv
from robomutual.envs.rendering import FastRenderer
from robomutual.envs.tasks import families, suite_tasks
from robomutual.errors import InputError

SIZE = 32


@pytest.mark.parametrize("suite", ["ambiguous", "mt50"])
def test_reset_step_render_every_scene(suite):
    for spec in suite_tasks(suite):
        env = MetaWorldTaskEnv(spec, image_size=SIZE, max_steps=5)
        try:
            obs, info = env.reset(seed=0)
            assert set(obs) == {"agentview", "wrist", "state"}  # no goal coordinates for the policy
            assert obs["agentview"].shape == (SIZE, SIZE, 3) and obs["agentview"].dtype == np.uint8
            assert obs["state"].shape == (4,) and info["expert_obs"].shape == (39,)
            assert env.observation_space.contains(obs)
            assert obs["agentview"].std() > 5, f"{spec.key}: blank agent view"
            _, _, _, truncated, info = env.step(env.action_space.sample())
            assert not truncated and isinstance(info["is_success"], bool)
            assert env.task_description == spec.instruction
        finally:
            env.close()


@pytest.mark.parametrize("family", sorted(families("ambiguous")))
def test_family_tasks_start_from_the_same_state_distribution(family):
    """Same seed -> the same observation (images and state) in every task of a family; seeds vary it."""
    envs = [MetaWorldTaskEnv(spec, image_size=SIZE) for spec in families("ambiguous")[family]]
    try:
        starts = [[env.reset(seed=seed)[0] for seed in range(4)] for env in envs]
        for other in starts[1:]:
            for a, b in zip(starts[0], other, strict=True):
                for key in ("agentview", "wrist", "state"):
                    np.testing.assert_array_equal(a[key], b[key], err_msg=f"{family}: {key} tells the tasks apart")
        first = starts[0]
        assert any(not np.array_equal(first[0]["agentview"], s["agentview"]) for s in first[1:]), "no randomisation"
    finally:
        for env in envs:
            env.close()


@pytest.mark.parametrize("family", sorted(families("ambiguous")))
def test_one_expert_episode_per_family_succeeds(family):
    spec = families("ambiguous")[family][-1]
    env = MetaWorldTaskEnv(spec, image_size=SIZE, max_steps=300)
    try:
        episode = run_expert_episode(env, seed=123)
        assert episode.success, f"{spec.key}: expert failed in {len(episode)} steps"
    finally:
        env.close()


def test_same_seed_reproduces_and_goal_is_hidden_where_implied():
    spec = families("ambiguous")["faucet"][0]
    env = MetaWorldTaskEnv(spec, image_size=SIZE)
    try:
        a, b = env.reset(seed=5)[0], env.reset(seed=5)[0]
        np.testing.assert_array_equal(a["agentview"], b["agentview"])
        model = env._env.model
        hidden = [model.site(i).name for i in range(model.nsite) if model.site_group[i] == 5]
        assert {"goal_open", "goal_close"} <= set(hidden)
    finally:
        env.close()


@pytest.mark.parametrize("size", [16, 1000, 64.5, True])
def test_bad_image_sizes_fail(size):
    with pytest.raises(InputError, match="image_size"):
        MetaWorldTaskEnv("faucet-open", image_size=size)


def test_unknown_camera_and_action_shape_fail():
    with pytest.raises(ValueError, match="camera 'eye' does not exist"):
        MetaWorldTaskEnv("faucet-open", image_size=SIZE, agent_camera="eye")
    env = MetaWorldTaskEnv("faucet-open", image_size=SIZE)
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError, match=r"action must have shape \(4,\)"):
            env.step(np.zeros(7))
    finally:
        env.close()


def test_unknown_gl_backend_names_the_fix(monkeypatch):
    env = MetaWorldTaskEnv("faucet-open", image_size=SIZE, render_images=False)
    monkeypatch.setenv("MUJOCO_GL", "directx")
    with pytest.raises(InputError, match=r"MUJOCO_GL='directx'.*set MUJOCO_GL=egl"):
        FastRenderer(env._env.model, SIZE)
    env.close()
