"""The `wrong` control cannot pass by following the wrong prompt: real MuJoCo, scripted experts, no policy.

reach and pick-place start from identical states and share the goal; pick-place's expert carries the puck
through the goal, which is reach's success. A wrong-control episode of reach prompted with pick-place must
therefore fail when the policy does pick-place, and succeed only when it reaches without picking and placing.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from robomutual.cli import main
from robomutual.envs.experts import make_expert
from robomutual.envs.metaworld_env import MetaWorldTaskEnv
from robomutual.errors import InputError
from robomutual.eval.prompts import PromptSpec
from robomutual.eval.rollout import EpisodeJob, Outcome, episode_result, play_episode
from robomutual.eval.run import EvalConfig, eval_info, make_jobs
from robomutual.policy.train import TrainConfig, train
from tests.conftest import tiny_policy_config

SEED = 11


def _expert_actor(task: str):
    expert = make_expert(task)
    return lambda _obs, info: np.clip(expert.get_action(info["expert_obs"]), -1.0, 1.0).astype(np.float32)


@pytest.fixture
def reach():
    env = MetaWorldTaskEnv("reach", render_images=False, max_steps=150)
    probe = env.success_probe("pick-place")
    yield env, probe
    probe.close()
    env.close()


def test_shadow_starts_with_the_same_goal_and_puck(reach):
    env, probe = reach
    for seed in (SEED, SEED + 1):
        _, info = env.reset(seed=seed)
        probe.reset(seed)
        np.testing.assert_array_equal(probe.shadow.physics_state, env.physics_state)
        # the full 39-d vector: hand, puck position (4:7) and goal (36:39) as the reach episode has them
        np.testing.assert_array_equal(probe.shadow.expert_obs, info["expert_obs"])
    env.reset(seed=SEED)
    with pytest.raises(InputError, match="does not start where"):
        probe.reset(SEED + 1)  # a shadow drawn from another seed would judge another scene


def test_probe_flags_are_meta_worlds_own_success_of_the_prompted_task(reach):
    """The probe on reach's state says, at every step, what a real pick-place env driven the same way says."""
    env, probe = reach
    flags, actions = [], []
    act = _expert_actor("pick-place")
    obs, info = env.reset(seed=SEED)
    probe.reset(SEED)
    for _ in range(80):
        actions.append(act(obs, info))
        obs, _, _, _, info = env.step(actions[-1])
        flags.append(probe.success(actions[-1]))
    real = MetaWorldTaskEnv("pick-place", render_images=False, max_steps=150)
    try:
        real.reset(seed=SEED)
        truth = [real.step(a)[4]["is_success"] for a in actions]
        np.testing.assert_array_equal(real.physics_state, env.physics_state)  # one scene, one trajectory
    finally:
        real.close()
    assert any(truth) and flags == truth


@pytest.mark.parametrize("early_stop", [False, True])
def test_doing_the_prompted_task_fails_the_wrong_control(reach, early_stop):
    env, probe = reach
    outcome = play_episode(env, _expert_actor("pick-place"), SEED, 0, probe, early_stop=early_stop)
    assert outcome.prompt_first_success is not None and not outcome.success_any and not outcome.success_last
    if early_stop:  # the outcome is fixed at the prompted task's first success: no need to go on
        assert outcome.steps == outcome.prompt_first_success < env.max_steps
    else:
        assert outcome.first_success is not None  # reach's own criterion fired: plain scoring would count it
    job = EpisodeJob("reach", "ambiguous", 0, SEED, PromptSpec("text", text="pick", source_task="pick-place"), "wrong")
    result = episode_result(job, outcome, early_stop)
    assert result.task_success_any is (not early_stop) and not result.success_any
    assert result.prompt_guard and result.prompt_task_success_any


def test_doing_the_episode_task_passes_the_wrong_control(reach):
    env, probe = reach
    outcome = play_episode(env, _expert_actor("reach"), SEED, 0, probe, early_stop=True)
    assert outcome.success_any and outcome.prompt_first_success is None
    # early stop may not end it at reach's success: a later pick-place success would still revoke it
    assert outcome.first_success < outcome.steps == env.max_steps


def test_without_a_probe_scoring_is_plain_and_early_stop_ends_at_success():
    env = MetaWorldTaskEnv("reach", render_images=False, max_steps=150)
    try:
        outcome = play_episode(env, _expert_actor("pick-place"), SEED, 0, None, early_stop=True)
    finally:
        env.close()
    assert not outcome.guarded and outcome.success_any and outcome.steps == outcome.first_success


def test_a_later_prompted_success_revokes_an_earlier_one():
    outcome = Outcome(guarded=True, revokes=True)
    outcome.update(success=True, prompt_success=False)
    assert outcome.success_any and not outcome.settled  # could still be revoked
    outcome.update(success=True, prompt_success=True)
    assert not outcome.success_any and not outcome.success_last and outcome.settled


def test_revocation_is_one_way_reach_only():
    """Doing pick-place passes through reach's goal, not the reverse: only reach episodes are revoked, so a
    policy that ignores its prompt and does pick-place keeps its pick-place successes in the wrong control."""
    from robomutual.envs.tasks import get_task
    from robomutual.eval.rollout import _implied_by

    assert get_task("ambiguous", "reach").success_implied_by == ("pick-place",)
    assert get_task("ambiguous", "pick-place").success_implied_by == ()
    reach = EpisodeJob("reach", "ambiguous", 0, 0, PromptSpec("text", text="x", source_task="pick-place"), "wrong")
    pick = EpisodeJob("pick-place", "ambiguous", 0, 0, PromptSpec("text", text="x", source_task="reach"), "wrong")
    assert "pick-place" in _implied_by(reach) and "reach" not in _implied_by(pick)
    tracked = Outcome(guarded=True, revokes=False)
    tracked.update(success=False, prompt_success=True)  # the prompted task done first ...
    tracked.update(success=True, prompt_success=True)  # ... then the episode's own: it still counts
    assert tracked.success_any and tracked.prompt_first_success == 1 and tracked.settled


def test_probe_refuses_its_own_task_and_another_scene():
    env = MetaWorldTaskEnv("reach", render_images=False)
    try:
        with pytest.raises(InputError, match="measures nothing"):
            env.success_probe("reach")
        with pytest.raises(InputError, match="do not share a scene"):
            env.success_probe("drawer-open")
    finally:
        env.close()


def _results(guard: bool, prompt_done: list[bool]):
    out = []
    for i, done in enumerate(prompt_done):
        job = EpisodeJob("reach" if i % 2 else "pick-place", "ambiguous", i, i,
                         PromptSpec("text", text="x", source_task="other"), "wrong")
        outcome = Outcome(guarded=guard, revokes=guard, steps=5, first_success=2, last_success=True,
                          prompt_first_success=3 if done and guard else None)
        out.append(episode_result(job, outcome, early_stop=True))
    return out


def test_eval_info_reports_prompted_task_success_with_early_stop():
    cfg = EvalConfig(policy="-", control="wrong", early_stop=True)
    info = eval_info(_results(True, [True, False, False, False]), cfg)
    agg = info["aggregated"]
    assert agg["prompt_task_guard"] is True and "success_last" not in agg
    assert agg["prompt_task_success_any"]["successes"] == 1 and agg["success_any"]["successes"] == 3
    assert {"ci95_low", "ci95_high"} <= set(agg["prompt_task_success_any"])
    for stats in info["per_task"].values():
        assert set(stats) == {"success_any", "prompt_task_success_any"}
    json.dumps(info)  # eval_info.json must serialise
    plain = eval_info(_results(False, [True, False]), cfg)["aggregated"]
    assert plain["prompt_task_guard"] is False and "not applied" in plain["prompt_task_guard_note"]
    assert "prompt_task_success_any" not in plain
    matched = eval_info(_results(False, [False]), EvalConfig(policy="-", early_stop=True))["aggregated"]
    assert not any(k.startswith("prompt_task") for k in matched)


def test_wrong_control_eval_with_early_stop_end_to_end(tiny_data, tmp_path):
    run = train(TrainConfig(dataset=str(tiny_data["episodes"]), embeddings=str(tiny_data["embeddings"]),
                            encoder_dir=str(tiny_data["encoder"]), policy=tiny_policy_config(), steps=1, batch_size=4,
                            output_dir=tmp_path / "train", progress=False, threads=1))
    out = tmp_path / "eval"
    assert main(["eval", f"--policy={run / 'checkpoints' / 'last'}", "--tasks=[reach,pick-place]", "--prompt=text",
                 "--control=wrong", "--early_stop", "--episodes=1", "--max_steps=3", "--image_size=32",
                 "--workers=1", "--videos_per_task=0", f"--output_dir={out}"]) == 0
    info = json.loads((out / "eval_info.json").read_text())
    assert info["aggregated"]["prompt_task_guard"] is True
    assert {"success_any", "prompt_task_success_any"} <= set(info["aggregated"])
    for episode in info["per_episode"]:
        assert episode["prompt_guard"] and episode["prompt_task"] != episode["task"]
        assert episode["success_last"] is None and isinstance(episode["prompt_task_success_any"], bool)


def test_probe_only_between_tasks_of_one_scene():
    from robomutual.envs.metaworld_env import SuccessProbe
    from robomutual.eval import rollout

    mt10 = make_jobs(EvalConfig(policy="-", suite="mt10", prompt="text", control="wrong", episodes=1))[0]
    ambiguous = make_jobs(EvalConfig(policy="-", tasks=["reach", "pick-place"], prompt="text", control="wrong",
                                     episodes=1))[0]
    matched = make_jobs(EvalConfig(policy="-", tasks=["reach", "pick-place"], prompt="text", episodes=1))[0]
    envs = [MetaWorldTaskEnv(job.task, suite=job.suite, render_images=False) for job in (mt10, ambiguous)]
    try:
        assert rollout._probe_for(mt10, envs[0]) is None  # other scene: plain scoring, recorded as unguarded
        assert rollout._probe_for(matched, envs[1]) is None
        probe = rollout._probe_for(ambiguous, envs[1])
        assert isinstance(probe, SuccessProbe) and probe.task.name == ambiguous.prompt.source_task != ambiguous.task
    finally:
        for p in rollout._state.pop("probes", {}).values():
            p.close()
        for env in envs:
            env.close()
