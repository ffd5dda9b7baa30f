"""The goal bank saved with a policy, and the projection of other-modality prompts into it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robomutual.cli import main
from robomutual.data.embeddings import EmbeddingSet
from robomutual.errors import IncompatibleError, InputError
from robomutual.gap.ops import memory_projection
from robomutual.policy import Policy, TextPrompt, VisualPrompt
from robomutual.policy.bank_rebuild import rebuild_goal_bank
from robomutual.policy.goal_bank import BANK_FILE, GoalBank
from robomutual.policy.train import TrainConfig, train
from robomutual.prompt_projection import ProjectionConfig
from tests.conftest import tiny_policy_config


def _trained(tiny_data, out, modality):
    run = train(TrainConfig(dataset=str(tiny_data["episodes"]), embeddings=str(tiny_data["embeddings"]),
                            encoder_dir=str(tiny_data["encoder"]),
                            policy=tiny_policy_config(goal_to_denoiser=True, train_modality=modality),
                            steps=2, batch_size=8, warmup_steps=1, output_dir=out / "train", progress=False,
                            threads=1))
    return run / "checkpoints" / "last"


@pytest.fixture(scope="module")
def visual_policy(tiny_data, tmp_path_factory):
    return _trained(tiny_data, tmp_path_factory.mktemp("bank_policy"), "visual")


@pytest.fixture(scope="module")
def text_policy(tiny_data, tmp_path_factory):
    return _trained(tiny_data, tmp_path_factory.mktemp("bank_text_policy"), "text")


def test_the_bank_holds_every_training_demo_goal_and_its_instruction(visual_policy, tiny_data):
    bank = GoalBank.load(visual_policy)
    emb = EmbeddingSet.load(tiny_data["embeddings"])
    # the square corpus: every demo of the folder is a training demo, each once
    row_of = {tuple(v.tolist()): i for i, v in enumerate(emb.visual.float())}
    rows = [row_of[tuple(v.tolist())] for v in bank.visual]
    assert sorted(rows) == list(range(len(emb.visual)))
    canonical = {emb.task_names[int(t)]: emb.text[i] for i, t in enumerate(emb.text_task)
                 if emb.text_is_canonical[i]}
    assert bank.demos == [emb.visual_episode[row] for row in rows]
    for row, task in zip(rows, bank.tasks, strict=True):
        assert emb.task_names[int(emb.visual_task[row])] == task
        torch.testing.assert_close(bank.text[rows.index(row)], canonical[task].float())


def test_a_rebuilt_bank_equals_the_one_training_saved(visual_policy, tmp_path):
    import shutil

    copy = tmp_path / "ckpt"
    shutil.copytree(visual_policy, copy)
    (copy / BANK_FILE).unlink()
    with pytest.raises(FileNotFoundError, match=r"robomutual goal-bank --policy="):
        Policy.from_pretrained(copy, projection=ProjectionConfig("bank"))
    main(["goal-bank", f"--policy={copy}"])
    saved, rebuilt = GoalBank.load(visual_policy), GoalBank.load(copy)
    torch.testing.assert_close(rebuilt.visual, saved.visual)
    torch.testing.assert_close(rebuilt.text, saved.text)
    assert rebuilt.tasks == saved.tasks


def _frames():
    return np.zeros((32, 32, 3), np.uint8), np.full((32, 32, 3), 255, np.uint8)


@pytest.mark.parametrize("trained", ["visual", "text"])
@pytest.mark.parametrize("mode", ["bank", "paired"])
def test_projection_moves_only_prompts_of_the_other_modality(visual_policy, text_policy, trained, mode):
    checkpoint = visual_policy if trained == "visual" else text_policy
    plain = Policy.from_pretrained(checkpoint)
    projected = Policy.from_pretrained(checkpoint, projection=ProjectionConfig(mode, temperature=0.05))
    bank = GoalBank.load(checkpoint)
    other = "text" if trained == "visual" else "visual"
    prompts = {"text": TextPrompt("move the square to the left"), "visual": VisualPrompt(*_frames())}
    # the policy's own modality passes unchanged
    torch.testing.assert_close(projected.goal_vector(prompts[trained]), plain.goal_vector(prompts[trained]))
    # the other: softmax over cosines with the collapsed training goals (bank) or the same demos' embeddings in the
    # prompt's modality (paired), mixing the training goals
    with torch.no_grad():
        values = plain.model.goal_vectors(getattr(bank, trained), trained)
        keys = values if mode == "bank" else plain.model.goal_vectors(getattr(bank, other), other)
    as_is = plain.goal_vector(prompts[other])
    want = memory_projection(as_is, keys, values, 0.05)
    torch.testing.assert_close(projected.goal_vector(prompts[other]), want)
    assert not torch.allclose(want, as_is)
    # it lands nearer the training goals than the prompt as it is
    assert float((want @ values.T).max()) > float((as_is @ values.T).max())


def test_a_bank_is_rebuilt_only_from_the_demos_training_read(visual_policy, tiny_data, tmp_path):
    import json
    import shutil

    import h5py

    copy = tmp_path / "ckpt"
    shutil.copytree(visual_policy, copy)
    data = tmp_path / "episodes"
    shutil.copytree(tiny_data["episodes"], data)
    first = sorted(data.glob("*.hdf5"))[0]
    with h5py.File(first, "a") as f:  # a demo regenerated since training: other actions, same name
        actions = f["data/demo_0/actions"]
        actions[...] = actions[...] + 0.5
    meta = json.loads((copy / "config.json").read_text())
    (copy / "config.json").write_text(json.dumps({**meta, "dataset": str(data)}))
    with pytest.raises(IncompatibleError, match="is not the demo the embedding file embedded"):
        rebuild_goal_bank(copy)


def test_projection_is_refused_without_a_bank_and_for_a_policy_of_both_modalities(visual_policy):
    plain = Policy.from_pretrained(visual_policy)
    with pytest.raises(InputError, match="needs the policy's goal bank"):
        Policy(plain.model, plain.encoder, projection=ProjectionConfig("bank"))
    plain.model.cfg.train_modality = "both"
    with pytest.raises(InputError, match="no other modality"):
        Policy(plain.model, plain.encoder, projection=ProjectionConfig("bank"), goal_bank=GoalBank.load(visual_policy))
    with pytest.raises(InputError, match="not one of"):
        ProjectionConfig("decap")


def _margin_by_loop(queries, keys, values, tasks, temperature):
    """choose_temperature's score, one demo at a time: project the demo's query into the other demos' memory and
    take its cosine with its task's mean goal (without its own) minus the best other task's."""
    names = sorted(set(tasks))

    def proto(task, leave_out=None):
        rows = [i for i, u in enumerate(tasks) if u == task and i != leave_out]
        return torch.nn.functional.normalize(values[rows].mean(0), dim=0)

    margins = []
    for i in range(len(tasks)):
        rest = [j for j in range(len(tasks)) if j != i]
        w = torch.softmax(keys[rest] @ queries[i] / temperature, 0)
        p = torch.nn.functional.normalize(w @ values[rest], dim=0)
        margins.append(float(p @ proto(tasks[i], leave_out=i)) - max(float(p @ proto(t)) for t in names
                                                                       if t != tasks[i]))
    return float(np.mean(margins))


@pytest.mark.parametrize("trained", ["visual", "text"])
@pytest.mark.parametrize("mode", ["bank", "paired"])
def test_the_auto_temperature_is_chosen_on_the_training_demos_and_recorded(visual_policy, text_policy, trained,
                                                                           mode, monkeypatch):
    from robomutual.policy import goal_bank
    from robomutual.policy.goal_bank import TEMPERATURE_GRID, choose_temperature, temperature_margins

    checkpoint = visual_policy if trained == "visual" else text_policy
    policy, bank = Policy.from_pretrained(checkpoint), GoalBank.load(checkpoint)
    other = "text" if trained == "visual" else "visual"
    with torch.no_grad():
        values = policy.model.goal_vectors(getattr(bank, trained), trained)
        queries = policy.model.goal_vectors(getattr(bank, other), other)
    keys = values if mode == "bank" else queries
    scores = [_margin_by_loop(queries, keys, values, bank.tasks, t) for t in TEMPERATURE_GRID]
    best = next(t for t, score in zip(TEMPERATURE_GRID, scores, strict=True) if score >= max(scores) - 1e-6)
    assert choose_temperature(policy.model, bank, mode) == best, scores
    assert temperature_margins(policy.model, bank, mode) == pytest.approx(scores, abs=1e-5)
    with monkeypatch.context() as patch:  # the queries scored a few at a time, as for a dataset too large at once
        patch.setattr(goal_bank, "RULE_CHUNK", 3)
        assert len(bank.tasks) > 3 and temperature_margins(policy.model, bank, mode) == pytest.approx(scores, abs=1e-5)
    assert bank.temperatures[mode] == best  # training recorded it in the checkpoint's bank
    auto = Policy.from_pretrained(checkpoint, projection=ProjectionConfig(mode))  # the default is auto
    assert auto.projector.temperature == best
    fixed = Policy.from_pretrained(checkpoint, projection=ProjectionConfig(mode, temperature="0.05"))
    assert fixed.projector.temperature == 0.05


def test_a_projection_temperature_is_a_positive_number_or_auto():
    assert ProjectionConfig("bank").temperature == "auto"
    assert ProjectionConfig("bank", temperature="0.01").temperature == 0.01
    for bad in ("hot", "0", -1.0, "inf"):
        with pytest.raises(InputError, match="temperature"):
            ProjectionConfig("bank", temperature=bad)
