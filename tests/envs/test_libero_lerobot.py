"""A LIBERO LeRobot conversion end to end: embed, train on visual goals, evaluate in LIBERO's simulator.

The dataset is written with pyarrow in the public conversions' schema (lerobot itself pins other torch versions):
``observation.images.image`` / ``observation.images.wrist_image`` (upright, i.e. turned 180 degrees from what the
simulator renders), 8-d ``observation.state`` (eef position, axis-angle, gripper qpos), 7-d ``action``, and the
instruction as the episode's task.
"""

from __future__ import annotations

import json

import pytest

pytest.importorskip("libero.libero", reason="the `libero` extra is not installed: pip install 'robomutual[libero]'")

from robomutual.cli import main
from robomutual.data.keys import DataKeys
from robomutual.policy.checkpoint import meta_keys
from tests.conftest import tiny_policy_config
from tests.data.layouts import episode_arrays, write_lerobot_v3

TASK, INSTRUCTION = "open_the_middle_drawer_of_the_cabinet", "open the middle drawer of the cabinet"


def test_a_libero_lerobot_conversion_embeds_trains_and_runs_in_libero(tmp_path):
    from robomutual.embed import embed_dataset
    from robomutual.encoders import EncoderConfig, MultimodalEncoder
    from robomutual.policy.train import TrainConfig, train

    episodes = [(INSTRUCTION, episode_arrays(6, 32, seed=s, action_dim=7, state_dim=8)) for s in range(2)]
    episodes.append(("put the bowl on the stove", episode_arrays(5, 32, seed=2, action_dim=7, state_dim=8)))
    write_lerobot_v3(tmp_path / "libero_lerobot", episodes)
    keys = DataKeys(rotate180=True)  # upright conversion images -> the simulator's orientation
    encoder = MultimodalEncoder(EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)).eval()
    encoder.save(tmp_path / "encoder")
    embed_dataset(encoder, tmp_path / "libero_lerobot", keys=keys).save(tmp_path / "emb.safetensors")
    run = train(TrainConfig(dataset=str(tmp_path / "libero_lerobot"), embeddings=str(tmp_path / "emb.safetensors"),
                            encoder_dir=str(tmp_path / "encoder"), keys=keys, policy=tiny_policy_config(), steps=2,
                            batch_size=4, warmup_steps=1, output_dir=tmp_path / "train", progress=False, threads=1))
    policy = run / "checkpoints" / "last"
    assert meta_keys(policy) == keys
    assert json.loads((policy / "config.json").read_text())["policy"]["state_dim"] == 8
    for prompt in ("visual", "text"):
        out = tmp_path / f"eval_{prompt}"
        # visual prompts: the conversion's own demos, found by the task's instruction and read with the policy's
        # keys (turned as in training); the simulator gives the 8-d state the policy was trained on
        assert main(["eval", f"--policy={policy}", "--suite=libero_goal", f"--tasks=[{TASK}]", f"--prompt={prompt}",
                     f"--prompt_dataset={tmp_path / 'libero_lerobot'}", "--episodes=1", "--max_steps=2",
                     "--image_size=32", "--workers=1", "--videos_per_task=0", f"--output_dir={out}"]) == 0
        info = json.loads((out / "eval_info.json").read_text())
        assert [e["task"] for e in info["per_episode"]] == [TASK] and info["per_episode"][0]["steps"] == 2
