"""Evaluation renders only the observations the policy reads, with the same episode as rendering every step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robomutual.envs.experts import make_expert
from robomutual.envs.metaworld_env import MetaWorldTaskEnv
from robomutual.eval.rollout import play_episode
from robomutual.policy.execution import ChunkExecutor


class ExpertChunks:
    """A receding-horizon actor: every `chunk` steps it reads the observation (its image and the expert's view of the
    state) and queues drawer-close's expert action `chunk` times, as a chunked policy would."""

    def __init__(self, env: MetaWorldTaskEnv, chunk: int = 4) -> None:
        self.env, self.chunk = env, chunk
        self.executor = ChunkExecutor("receding")
        self.expert = make_expert("drawer-close")
        self.read: list[np.ndarray] = []  # the images the actor read, in order

    @property
    def will_predict(self) -> bool:
        return self.executor.will_predict

    def __call__(self, obs: dict, info: dict) -> np.ndarray:
        def predict() -> torch.Tensor:
            self.read.append(obs["agentview"].copy())  # KeyError if the observation was not rendered
            action = np.clip(self.expert.get_action(info["expert_obs"]), -1, 1).astype(np.float32)
            return torch.from_numpy(np.repeat(action[None], self.chunk, 0))
        return self.executor.step(predict)


@pytest.fixture
def env():
    env = MetaWorldTaskEnv("drawer-close", image_size=32, max_steps=40)
    yield env
    env.close()


def test_lazy_rendering_reads_the_same_observations_and_renders_a_chunk_fewer(env, monkeypatch):
    renders = []
    real = env.render_camera
    monkeypatch.setattr(env, "render_camera", lambda camera: renders.append(camera) or real(camera))
    runs = {}
    for lazy in (False, True):
        renders.clear()
        actor = ExpertChunks(env)
        outcome = play_episode(env, actor, seed=3, init_state=0, reads_next=(lambda a=actor: a.will_predict)
                               if lazy else None)
        runs[lazy] = (outcome, actor.read, len(renders))
    (eager, eager_read, eager_renders), (lazy, lazy_read, lazy_renders) = runs[False], runs[True]
    assert eager.first_success is not None  # the episode has an outcome to compare (the expert closes the drawer)
    assert (lazy.steps, lazy.first_success, lazy.last_success) == (eager.steps, eager.first_success, eager.last_success)
    assert len(lazy_read) == len(eager_read) == -(-eager.steps // 4)  # one read per chunk of 4
    for a, b in zip(eager_read, lazy_read, strict=True):
        np.testing.assert_array_equal(a, b)  # the same pixels where the policy looks
    assert eager_renders == 2 * (eager.steps + 1)  # both cameras at reset and every step
    # both cameras only where a chunk is predicted, and at most once more: the observation after the last step
    # (the episode ends there, which the actor cannot know)
    assert lazy_renders in (2 * len(lazy_read), 2 * (len(lazy_read) + 1))
    assert env.render_images  # left rendering for whoever uses the env next


def test_recording_frames_renders_every_step(env):
    frames = []
    actor = ExpertChunks(env)
    outcome = play_episode(env, actor, seed=3, init_state=0, on_frame=lambda obs: frames.append(obs["agentview"]),
                           reads_next=lambda: actor.will_predict)
    assert len(frames) == outcome.steps + 1  # a video needs every frame, so nothing is skipped
