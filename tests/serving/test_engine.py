"""In process: batched sampling with per-row noise, chunk execution equal to Policy's, sessions, prompt cache,
and a bad row failing only its own request."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("msgpack", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")

from robomutual.errors import InputError
from robomutual.policy.execution import ChunkExecutor
from robomutual.policy.inference import Policy, TextPrompt, VisualPrompt
from robomutual.serving.batcher import Job
from robomutual.serving.engine import PolicyEngine
from robomutual.serving.protocol import GoalImage, RequestError, build_request, parse_request
from robomutual.serving.sampler import sample_rows
from robomutual.serving.wire import packb, unpackb
from tests.serving.conftest import observation


def _rows(policy, seeds, sizes=None):
    obs = [observation(s, size=(sizes or {}).get(s, 32)) for s in seeds]
    goal = policy.goal_vector(TextPrompt("move the square to the left"))
    return ([torch.as_tensor(o["agentview"])[None] for o in obs], [torch.as_tensor(o["wrist"])[None] for o in obs],
            [torch.as_tensor(o["state"])[None] for o in obs], [goal] * len(obs))


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_sample_rows_at_batch_one_is_sample_chunk_exactly(tiny_checkpoint, sampler):
    policy = Policy.from_pretrained(tiny_checkpoint)
    agent, wrist, state, goal = _rows(policy, [0])
    ours = sample_rows(policy.model, agent, wrist, state, goal, [torch.Generator().manual_seed(5)], sampler)
    theirs = policy.model.sample_chunk(agent[0], wrist[0], state[0], goal[0], sampler=sampler,
                                       generator=torch.Generator().manual_seed(5))
    # a list of one generator (the per-row path) draws exactly what the generator itself draws
    listed = policy.model.sample_chunk(agent[0], wrist[0], state[0], goal[0], sampler=sampler,
                                       generator=[torch.Generator().manual_seed(5)])
    assert torch.equal(ours, theirs) and torch.equal(listed, theirs)
    other = policy.model.sample_chunk(agent[0], wrist[0], state[0], goal[0], sampler=sampler,
                                      generator=torch.Generator().manual_seed(6))
    assert not torch.allclose(other, theirs, atol=1e-3)  # the seed reaches the chunk


@pytest.mark.parametrize("sizes", [None, {2: 48}], ids=["one-batch", "row-by-row"])  # a row at another camera size
@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_each_row_of_a_batch_is_what_it_would_be_alone(tiny_checkpoint, sampler, sizes):
    policy = Policy.from_pretrained(tiny_checkpoint)
    seeds = [1, 2, 3]
    agent, wrist, state, goal = _rows(policy, seeds, sizes=sizes)
    batch = sample_rows(policy.model, agent, wrist, state, goal, [torch.Generator().manual_seed(s) for s in seeds],
                        sampler)
    for i, s in enumerate(seeds):
        alone = sample_rows(policy.model, agent[i:i + 1], wrist[i:i + 1], state[i:i + 1], goal[i:i + 1],
                            [torch.Generator().manual_seed(s)], sampler)[0]
        torch.testing.assert_close(batch[i], alone, atol=1e-5, rtol=1e-5)
    # per-row seeds matter: the same row under another seed gives another chunk
    other = sample_rows(policy.model, agent[:1], wrist[:1], state[:1], goal[:1], [torch.Generator().manual_seed(99)],
                        sampler)[0]
    assert not torch.allclose(batch[0], other, atol=1e-3)


@pytest.mark.parametrize("execution", ["ensemble", "receding"])
def test_chunk_executor_acts_exactly_as_policy_select_action(tiny_checkpoint, execution):
    policy = Policy.from_pretrained(tiny_checkpoint, execution=execution, seed=4)
    executor = ChunkExecutor(execution)
    generator = torch.Generator().manual_seed(4)
    prompt = TextPrompt("move the square to the right")
    goal = policy.goal_vector(prompt)
    for episode in range(2):
        policy.reset()
        executor.reset()
        generator.manual_seed(4)
        for t in range(7):
            obs = observation(10 * episode + t)

            def predict(obs=obs):
                return policy.model.sample_chunk(torch.as_tensor(obs["agentview"])[None],
                                                 torch.as_tensor(obs["wrist"])[None],
                                                 torch.as_tensor(obs["state"])[None], goal, generator=generator)[0]

            expected = policy.select_action(obs, prompt)
            assert np.array_equal(executor.step(predict), expected), (episode, t)


def _job(engine, session, obs, prompt, **kw):
    return Job(session, parse_request(unpackb(packb(build_request(obs, prompt, **kw))), engine.state_dim))


def test_engine_sessions_seed_episodes_and_the_cache_encodes_each_prompt_once(tiny_checkpoint):
    engine = PolicyEngine(tiny_checkpoint, seed=0, threads=1)
    engine.load()
    calls = []
    real = engine.policy.goal_vector
    engine.policy.goal_vector = lambda p: calls.append(p) or real(p)
    a, b = engine.new_session(), engine.new_session()
    obs0, obs1 = observation(0), observation(1)
    first = engine.run_batch([_job(engine, a, obs0, "go left"), _job(engine, b, obs0, "go left")])
    # two sessions at the default seed, same input, one batch: the same chunk; the prompt encoded once
    assert np.allclose(first[0].actions, first[1].actions, atol=1e-5) and len(calls) == 1
    assert not first[0].prompt_cached and first[1].prompt_cached
    later = engine.run_batch([_job(engine, a, obs1, "go left")])[0]
    assert later.prompt_cached and len(calls) == 1 and not np.allclose(later.actions, first[0].actions)
    # reset with seed 0 replays the first chunk exactly (the generator restarts, as Policy.reset does)
    replay = engine.run_batch([_job(engine, a, obs0, "go left", reset=True, seed=0)])[0]
    np.testing.assert_allclose(replay.actions, first[0].actions, atol=1e-5)
    reseeded = engine.run_batch([_job(engine, a, obs0, "go left", reset=True, seed=1)])[0]
    assert not np.allclose(reseeded.actions, first[0].actions, atol=1e-3)


def test_goal_image_starts_from_the_episodes_first_observation(tiny_checkpoint):
    engine = PolicyEngine(tiny_checkpoint, threads=1)
    engine.load()
    start, later, goal = observation(0), observation(1), observation(2)["agentview"]
    session, pair_session = engine.new_session(), engine.new_session()
    engine.run_batch([_job(engine, session, start, GoalImage(goal))])
    got = engine.run_batch([_job(engine, session, later, GoalImage(goal))])[0]
    engine.run_batch([_job(engine, pair_session, start, VisualPrompt(start["agentview"], goal))])
    want = engine.run_batch([_job(engine, pair_session, later, VisualPrompt(start["agentview"], goal))])[0]
    assert np.array_equal(got.actions, want.actions)
    # a reset makes that request's observation the new start frame
    after_reset = engine.run_batch([_job(engine, session, later, GoalImage(goal), reset=True)])[0]
    fresh = engine.new_session()
    direct = engine.run_batch([_job(engine, fresh, later, VisualPrompt(later["agentview"], goal))])[0]
    assert np.array_equal(after_reset.actions, direct.actions)
    # a goal picture at another size than the start frame is refused, naming both keys
    small = engine.run_batch([_job(engine, session, later, GoalImage(goal[:16, :16]))])[0]
    assert isinstance(small, RequestError) and "goal/image" in str(small) and "observation/image" in str(small)


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_a_bad_row_fails_only_its_own_request(tiny_checkpoint, sampler):
    engine = PolicyEngine(tiny_checkpoint, sampler=sampler, threads=1)
    engine.load()
    model, real_sample, real_goal = engine.policy.model, engine.policy.model.sample_chunk, engine.policy.goal_vector
    calls = []

    def sample_chunk(agent, wrist, state, goal, **kw):
        calls.append(state.shape[0])
        chunk = real_sample(agent, wrist, state, goal, **kw)  # draws from the generators, then fails
        if (state == 99).any():
            raise RuntimeError("this row breaks the model")
        return chunk

    def goal_vector(prompt):
        if getattr(prompt, "text", None) == "explode":
            raise RuntimeError("this prompt breaks the encoder")
        return real_goal(prompt)

    model.sample_chunk, engine.policy.goal_vector = sample_chunk, goal_vector
    good, other = observation(0), observation(1)
    bad = {**observation(2), "state": np.array([99, 0, 0, 0], np.float32)}
    sessions = [engine.new_session() for _ in range(4)]
    jobs = [_job(engine, sessions[0], good, "go left"), _job(engine, sessions[1], bad, "go left"),
            _job(engine, sessions[2], good, "explode"), _job(engine, sessions[3], other, "go left")]
    results = engine.run_batch(jobs)
    assert calls == [3, 1, 1, 1]  # the batch of three good-goal rows failed, then each row ran alone
    assert isinstance(results[1], RuntimeError) and "breaks the model" in str(results[1])
    assert isinstance(results[2], RuntimeError) and "breaks the encoder" in str(results[2])
    assert not sessions[1].started and not sessions[2].started  # a failed request changes nothing
    # the good rows got exactly the chunks they get alone (their noise restarted from before the failed batch)
    for result, obs in ((results[0], good), (results[3], other)):
        alone = engine.run_batch([_job(engine, engine.new_session(), obs, "go left")])[0]
        assert np.array_equal(result.actions, alone.actions)
    # and the failed row's session goes on as if the failure had not happened
    retry = engine.run_batch([_job(engine, sessions[1], good, "go left")])[0]
    assert np.array_equal(retry.actions, results[0].actions)


def test_no_non_finite_action_leaves_the_engine(tiny_checkpoint):
    engine = PolicyEngine(tiny_checkpoint, threads=1)
    engine.load()
    good = observation(0)
    extreme = {**observation(1), "state": np.array([3e38, -3e38, 0, 0], np.float32)}  # finite, but overflows
    sessions = [engine.new_session(), engine.new_session()]
    results = engine.run_batch([_job(engine, sessions[0], good, "go left"), _job(engine, sessions[1], extreme, "go left")])
    assert np.isfinite(results[0].actions).all()
    assert isinstance(results[1], RequestError) and "non-finite actions" in str(results[1])
    assert not sessions[1].started  # the refused row changes nothing in its session
    alone = engine.run_batch([_job(engine, engine.new_session(), good, "go left")])[0]
    np.testing.assert_allclose(results[0].actions, alone.actions, atol=1e-5)  # the other row is unaffected


def test_a_projecting_engine_answers_text_with_the_projected_goal_and_says_so(tiny_checkpoint):
    from robomutual.prompt_projection import ProjectionConfig

    projection = ProjectionConfig("bank", temperature=0.05)
    engine = PolicyEngine(tiny_checkpoint, seed=0, threads=1, projection=projection)
    engine.load()
    meta = engine.metadata()["policy"]
    assert meta["projection"] == {"mode": "bank", "temperature": 0.05} and meta["train_modality"] == "visual"
    session = engine.new_session()
    served = engine.run_batch([_job(engine, session, observation(0), "go left")])[0]
    local = Policy.from_pretrained(tiny_checkpoint, seed=0, projection=projection)
    plain = Policy.from_pretrained(tiny_checkpoint, seed=0)
    obs = observation(0)
    inputs = [torch.as_tensor(obs[k])[None] for k in ("agentview", "wrist")] + [torch.as_tensor(obs["state"])[None]]

    def chunk(policy):
        goal = policy.goal_vector(TextPrompt("go left"))
        return policy.model.sample_chunk(*inputs, goal, generator=torch.Generator().manual_seed(0))[0].numpy()

    # the session's first chunk at the default seed is the projecting policy's, not the plain one's
    np.testing.assert_allclose(served.actions, chunk(local), atol=1e-5)
    assert not np.allclose(served.actions, chunk(plain), atol=1e-3)


def test_bf16_when_acting_is_off_by_default_on_a_cpu_and_close_to_fp32_when_asked(tiny_checkpoint):
    from robomutual.runtime import inference_bf16

    assert inference_bf16("auto", "cpu") is False
    with pytest.raises(InputError, match="bf16"):
        inference_bf16("yes", "cpu")
    fp32 = PolicyEngine(tiny_checkpoint, seed=0, threads=1)
    bf16 = PolicyEngine(tiny_checkpoint, seed=0, threads=1, bf16="true")
    chunks = []
    for engine in (fp32, bf16):
        engine.load()
        chunks.append(engine.run_batch([_job(engine, engine.new_session(), observation(0), "go left")])[0].actions)
    assert fp32.metadata()["policy"]["bf16"] is False and bf16.metadata()["policy"]["bf16"] is True
    # the same policy: bf16 rounding moves the actions a little, not to other actions
    assert not np.array_equal(chunks[0], chunks[1])
    np.testing.assert_allclose(chunks[0], chunks[1], atol=0.05)
