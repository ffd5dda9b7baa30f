"""Dataset keys (--keys.*): other camera / state / action names, one camera or three, rotated images."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from robomutual.data.episodes import FrameReader, demo_for, index_episodes
from robomutual.data.keys import DataKeys
from robomutual.errors import InputError
from tests.data.layouts import episode_arrays, write_lerobot_v3, write_official_libero

OPENPI = DataKeys(agent="image", wrist="wrist_image", state="state", action="actions")


def _openpi_dataset(root, episodes):
    write_lerobot_v3(root, episodes, images="image", camera_keys=("image", "wrist_image"), state_key="state",
                     action_key="actions")


def test_openpi_style_lerobot_keys_read_with_flags_and_are_refused_without(tmp_path):
    episodes = [("open the drawer", episode_arrays(6, 16, seed=0))]
    _openpi_dataset(tmp_path / "ds", episodes)
    with pytest.raises(InputError, match=r"--keys.state=<feature>.*'actions'.*'state'"):
        index_episodes(tmp_path / "ds")
    demo = demo_for(index_episodes(tmp_path / "ds", OPENPI)[0])
    np.testing.assert_array_equal(demo.frames("agent", [0, 5]), episodes[0][1]["agent"][[0, 5]])
    np.testing.assert_array_equal(demo.frames("wrist", [1]), episodes[0][1]["wrist"][[1]])
    np.testing.assert_allclose(demo.actions(), episodes[0][1]["actions"])
    np.testing.assert_allclose(demo.robot_states(), episodes[0][1]["robot_states"])


def test_three_cameras_need_the_agent_named_and_one_camera_reads_single_view(tmp_path):
    ep = episode_arrays(5, 16, seed=2)
    ep["top"] = ep["agent"][:, ::-1].copy()
    cams = ("observation.images.front", "observation.images.top", "observation.images.wrist")
    write_lerobot_v3(tmp_path / "three", [("stack", ep)], images="image", camera_keys=cams,
                     camera_sources=("agent", "top", "wrist"))
    with pytest.raises(InputError, match=r"--keys.agent=<feature>.*observation.images.top"):
        index_episodes(tmp_path / "three")
    keys = DataKeys(agent="observation.images.top")
    demo = demo_for(index_episodes(tmp_path / "three", keys)[0])
    np.testing.assert_array_equal(demo.frames("agent"), ep["top"])
    assert demo.cameras == ("agent", "wrist")
    single = demo_for(index_episodes(tmp_path / "three", DataKeys(agent="observation.images.front", wrist="none"))[0])
    assert single.cameras == ("agent",)
    with pytest.raises(InputError, match=r"--keys.wrist=observation\.images\.side is not among"):
        index_episodes(tmp_path / "three", DataKeys(agent="observation.images.front", wrist="observation.images.side"))


def test_hdf5_keys_name_other_paths_and_errors_list_what_the_file_holds(tmp_path):
    path = tmp_path / "robomimic_demo.hdf5"
    write_official_libero(path, "lift the cube", [5])
    with h5py.File(path, "a") as f:
        g = f["data/demo_0"]
        g["obs/front_image"] = g["obs/agentview_rgb"][:]
        g["obs/eef_pos"] = g["robot_states"][:, :3]
        del g["obs/agentview_rgb"]
    with pytest.raises(InputError, match=r"--keys.agent=<path>.*obs/front_image"):
        index_episodes(path)
    keys = DataKeys(agent="obs/front_image", state="obs/eef_pos")
    demo = demo_for(index_episodes(path, keys)[0])
    assert demo.frames("agent").shape == (5, 16, 16, 3) and demo.robot_states().shape == (5, 3)
    with pytest.raises(InputError, match=r"--keys\.action=<path>"):
        demo_for(index_episodes(path, DataKeys(agent="obs/front_image", action="obs/joint_velocity"))[0]).actions()
    with pytest.raises(InputError, match="no attribute 'lang'"):
        index_episodes(path, DataKeys(agent="obs/front_image", instruction="lang"))


def test_rotate180_turns_every_frame_and_keys_stay_with_the_index(tmp_path):
    episodes = [("open the drawer", episode_arrays(4, 16, seed=3))]
    write_lerobot_v3(tmp_path / "ds", episodes, images="image")
    plain = index_episodes(tmp_path / "ds")[0]
    turned = index_episodes(tmp_path / "ds", DataKeys(rotate180=True))[0]
    reader = FrameReader()
    np.testing.assert_array_equal(reader.read(turned, [0, 2]), reader.read(plain, [0, 2])[:, ::-1, ::-1])
    # the two index entries keep their own keys: reading one does not change the other
    np.testing.assert_array_equal(reader.read(plain, [1]), episodes[0][1]["agent"][[1]])


def test_eval_prompt_keys_default_to_the_policys_and_flags_override_them():
    trained = DataKeys(agent="image", wrist="none", rotate180=True)
    assert DataKeys().over(trained) == trained
    assert DataKeys(rotate180=False).over(trained) == DataKeys(agent="image", wrist="none", rotate180=False)
    assert DataKeys.from_dict(trained.to_dict()) == trained
    with pytest.raises(InputError, match="unknown dataset keys"):
        DataKeys.from_dict({"camera": "x"})
    with pytest.raises(InputError, match="agent view is required"):
        DataKeys(agent="none")


def test_prompt_demos_match_a_task_by_name_or_by_its_instruction(tmp_path):
    from robomutual.envs.tasks import TaskSpec
    from robomutual.eval.prompts import demos_by_task

    episodes = [("Open the top drawer.", episode_arrays(4, 16, seed=0)), ("put the bowl away", episode_arrays(4, 16))]
    write_lerobot_v3(tmp_path / "ds", episodes)
    refs = index_episodes(tmp_path / "ds")
    specs = [TaskSpec("open_the_top_drawer", "libero_goal", "open the top drawer", ()),
             TaskSpec("put the bowl away", "libero_goal", "place the bowl", ()),
             TaskSpec("other", "libero_goal", "turn on the stove", ())]
    found = demos_by_task(refs, specs)
    assert [r.instruction for r in found["open_the_top_drawer"]] == ["Open the top drawer."]
    assert [r.instruction for r in found["put the bowl away"]] == ["put the bowl away"]
    assert "other" not in found


def test_eval_reads_prompt_demos_with_the_policys_keys_and_refuses_them_across_formats(tmp_path):
    import json

    from robomutual.eval.prompts import PromptSpec, visual_prompt_frames
    from robomutual.eval.run import EvalConfig, prompt_keys

    episodes = [("open the drawer", episode_arrays(4, 16, seed=3))]
    write_lerobot_v3(tmp_path / "lerobot", episodes, images="image")
    (tmp_path / "hdf5").mkdir()
    write_official_libero(tmp_path / "hdf5" / "task_demo.hdf5", "open the drawer", [4])
    policy = tmp_path / "policy"
    policy.mkdir()
    (policy / "config.json").write_text(json.dumps({"data_keys": {"rotate180": True}, "data_format": "lerobot"}))
    keys = prompt_keys(EvalConfig(policy=str(policy), prompt_dataset=str(tmp_path / "lerobot")))
    assert keys == DataKeys(rotate180=True)
    first, last = visual_prompt_frames(PromptSpec("visual", demo_path=str(tmp_path / "lerobot"),
                                                  demo="episode_000000", keys=keys))
    np.testing.assert_array_equal(first, episodes[0][1]["agent"][0, ::-1, ::-1])
    np.testing.assert_array_equal(last, episodes[0][1]["agent"][-1, ::-1, ::-1])
    # LIBERO's own files prompting a policy trained on a conversion: the conversion's keys do not apply
    with pytest.raises(InputError, match=r"--keys\.rotate180=false"):
        prompt_keys(EvalConfig(policy=str(policy), prompt_dataset=str(tmp_path / "hdf5")))
    explicit = prompt_keys(EvalConfig(policy=str(policy), prompt_dataset=str(tmp_path / "hdf5"),
                                      keys=DataKeys(rotate180=False)))
    assert explicit.reads_like(DataKeys())
    # the server's metadata says the same as a checkpoint
    served = {"data": {"keys": {"rotate180": True}, "format": "lerobot"}}
    assert prompt_keys(EvalConfig(server="ws://x:1", prompt_dataset=str(tmp_path / "lerobot")), served) == keys
    assert DataKeys(wrist="None").single_view and DataKeys(rotate180=False).reads_like(DataKeys())
