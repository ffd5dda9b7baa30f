"""Partially labelled training: which demos keep their instruction, their goals, the extremes, resume, projection."""

from __future__ import annotations

import json
import random

import pytest
import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.errors import InputError
from robomutual.policy import Policy, TextPrompt, VisualPrompt
from robomutual.policy.checkpoint import load_policy
from robomutual.policy.data import ChunkDataset, labelled_demos
from robomutual.policy.goal_bank import GoalBank, choose_temperature
from robomutual.policy.train import TrainConfig, train
from robomutual.prompt_projection import ProjectionConfig
from tests.conftest import tiny_policy_config


def _names(tasks: int = 3, per_task: int = 50) -> tuple[list[str], list[str]]:
    names = [f"task{t}_demo.hdf5:demo_{i}" for t in range(tasks) for i in range(per_task)]
    return names, [n.split("_demo")[0] for n in names]


def test_the_labelled_demos_are_a_function_of_the_seed_and_the_demos_names():
    names, tasks = _names()
    has = [True] * len(names)
    picked = labelled_demos(names, tasks, has, 0.1, seed=0)
    for task in set(tasks):  # per task, round(0.1 x 50) = 5 labelled
        assert sum(p for p, t in zip(picked, tasks, strict=True) if t == task) == 5
    order = list(range(len(names)))
    random.Random(1).shuffle(order)
    shuffled = labelled_demos([names[i] for i in order], [tasks[i] for i in order], has, 0.1, seed=0)
    assert {names[i] for i, p in zip(order, shuffled, strict=True) if p} == \
        {n for n, p in zip(names, picked, strict=True) if p}  # the same demos in another order
    assert labelled_demos(names, tasks, has, 0.1, seed=1) != picked  # another seed, other demos
    assert sum(labelled_demos(names, tasks, has, 0.02, seed=0)) == 3  # at least one per task where fraction > 0
    assert not any(labelled_demos(names, tasks, has, 0.0, seed=0)) and all(labelled_demos(names, tasks, has, 1.0, 0))
    # a demo without an instruction is never labelled, even at 100%
    without = [i % 2 == 0 for i in range(len(names))]
    assert labelled_demos(names, tasks, without, 1.0, seed=0) == without
    with pytest.raises(InputError, match=r"text_fraction=1\.5"):
        labelled_demos(names, tasks, has, 1.5, seed=0)


def test_a_demos_goal_is_its_instruction_exactly_when_it_is_labelled(tiny_data):
    data = ChunkDataset.load(tiny_data["episodes"], EmbeddingSet.load(tiny_data["embeddings"]), 4, 32)
    with pytest.raises(InputError, match="label_demos"):
        data.batch(torch.arange(4), "labelled")
    kept = data.label_demos(0.5, seed=0)
    assert 0 < len(kept) < len(data.demo_names)
    rows = torch.arange(len(data))
    batch = data.batch(rows, "labelled")
    demos = data.frame_demo[rows]
    labelled = data.demo_labelled[demos]
    assert torch.equal(batch["goal_is_text"], labelled)
    torch.testing.assert_close(batch["goal"][labelled], data.goal_embeddings(demos[labelled], "text"))
    torch.testing.assert_close(batch["goal"][~labelled], data.goal_embeddings(demos[~labelled], "visual"))


def _train(tiny_data, out, modality, fraction=1.0, **kw):
    policy = tiny_policy_config(goal_to_denoiser=True, goal_dropout=0.1, train_modality=modality,
                                **({"text_fraction": fraction} if modality == "labelled" else {}))
    return train(TrainConfig(dataset=str(tiny_data["episodes"]), embeddings=str(tiny_data["embeddings"]),
                             encoder_dir=str(tiny_data["encoder"]), policy=policy, steps=3, batch_size=8,
                             warmup_steps=1, save_every=3, output_dir=out, progress=False, threads=1, **kw))


@pytest.mark.parametrize("fraction, same_as", [(0.0, "visual"), (1.0, "text")])
def test_no_labels_train_as_visual_goals_and_all_labels_as_text_bit_for_bit(tiny_data, tmp_path, fraction, same_as):
    labelled = load_policy(_train(tiny_data, tmp_path / "labelled", "labelled", fraction) / "checkpoints" / "last")
    plain = load_policy(_train(tiny_data, tmp_path / "plain", same_as) / "checkpoints" / "last")
    a, b = labelled[0].state_dict(), plain[0].state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert len(labelled[1]["labelled_demos"]) == (0 if fraction == 0 else len(GoalBank.load(
        _last(tmp_path / "labelled")).tasks))


def _last(run):
    return next(run.glob("**/checkpoints/last"))


def test_resume_refuses_another_fraction_or_other_labels(tiny_data, tmp_path):
    run = _train(tiny_data, tmp_path / "half", "labelled", 0.5)
    with pytest.raises(InputError, match="text_fraction"):
        _train(tiny_data, tmp_path / "more", "labelled", 0.9, resume=str(run))
    data = ChunkDataset.load(tiny_data["episodes"], EmbeddingSet.load(tiny_data["embeddings"]), 4, 32)
    mine = data.label_demos(0.5, seed=0)
    other_seed = next(s for s in range(1, 100) if data.label_demos(0.5, seed=s) != mine)  # one that labels others
    with pytest.raises(InputError, match="other labelled demos"):
        _train(tiny_data, tmp_path / "seed", "labelled", 0.5, resume=str(run), seed=other_seed)


def test_a_partially_labelled_policy_projects_both_modalities_into_the_goals_each_demo_trained_on(tiny_data,
                                                                                                  tmp_path):
    checkpoint = _train(tiny_data, tmp_path / "half", "labelled", 0.5) / "checkpoints" / "last"
    bank = GoalBank.load(checkpoint)
    meta = json.loads((checkpoint / "config.json").read_text())
    assert sum(bank.labelled) == len(meta["labelled_demos"]) and \
        [d for d, flag in zip(bank.demos, bank.labelled, strict=True) if flag] == meta["labelled_demos"]
    plain = Policy.from_pretrained(checkpoint)
    text, visual = TextPrompt("push the block somewhere"), VisualPrompt(
        torch.zeros(32, 32, 3, dtype=torch.uint8).numpy(), torch.full((32, 32, 3), 255, dtype=torch.uint8).numpy())
    flags = torch.tensor(bank.labelled)
    with torch.no_grad():
        goals = plain.model.goal_vectors(torch.where(flags[:, None], bank.text, bank.visual), flags)
    for mode in ("bank", "paired"):
        projected = Policy.from_pretrained(checkpoint, projection=ProjectionConfig(mode, temperature=0.05))
        assert projected.projector.temperature == 0.05
        assert bank.temperatures[mode] == choose_temperature(plain.model, bank, mode)
        for prompt in (text, visual):
            as_is, moved = plain.goal_vector(prompt), projected.goal_vector(prompt)
            assert not torch.allclose(moved, as_is)
            # a mix of the training goals: nearer them than the prompt as it is
            assert float((moved @ goals.T).max()) > float((as_is @ goals.T).max())
