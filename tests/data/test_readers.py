"""Readers on files in the exact official layouts: LIBERO HDF5 (official and ours) and LeRobotDataset v3,
through the same Demo objects and the same index every verb uses; and the error cases."""

from __future__ import annotations

import json
import re

import h5py
import numpy as np
import pytest

from robomutual.data.episodes import FrameReader, demo_for, index_episodes, open_demos
from robomutual.data.lerobot_v3 import read_lerobot
from robomutual.data.libero_hdf5 import read_libero_hdf5
from robomutual.errors import InputError
from tests.data.layouts import episode_arrays, write_lerobot_v3, write_official_libero


def test_official_libero_file_reads_with_its_problem_info_instruction(tmp_path):
    path = tmp_path / "open_the_middle_drawer_of_the_cabinet_demo.hdf5"
    written = write_official_libero(path, "open the middle drawer of the cabinet", [5, 7])
    task = read_libero_hdf5(path)
    assert task.instruction == "open the middle drawer of the cabinet"
    assert [d.name for d in task.demos] == ["demo_0", "demo_1"] and [d.length for d in task.demos] == [5, 7]
    demo = task.demos[1]
    np.testing.assert_array_equal(demo.frames("agent"), written[1]["agent"])
    np.testing.assert_array_equal(demo.frames("wrist", [6, 0, -1]), written[1]["wrist"][[6, 0, 6]])
    np.testing.assert_allclose(demo.actions(), written[1]["actions"], rtol=1e-6)
    assert demo.actions().dtype == np.float32 and demo.robot_states().shape == (7, 9)
    assert demo.dones().tolist() == [False] * 6 + [True]


def test_instruction_falls_back_to_the_file_name_less_the_scene_prefix(tmp_path):
    path = tmp_path / "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it_demo.hdf5"
    write_official_libero(path, None, [3])
    task = read_libero_hdf5(path)
    assert task.instruction == "turn on the stove and put the moka pot on it"
    assert index_episodes(tmp_path)[0].instruction == task.instruction


def test_our_files_read_through_the_same_reader(tmp_path):
    from tests.conftest import write_square_episodes

    write_square_episodes(tmp_path, num_tasks=2, demos=2, length=6, size=16)
    refs = index_episodes(tmp_path)
    assert {r.task for r in refs} == {"slide-left", "slide-right"}
    demo = demo_for(refs[0])
    assert demo.instruction == "move the square to the left" and demo.seed == 0
    assert demo.frames("agent").shape == (6, 16, 16, 3)


def test_lerobot_v3_video_dataset_yields_the_same_demos(tmp_path):
    episodes = [("open the drawer", episode_arrays(6, 16, seed=0)), ("close the drawer", episode_arrays(9, 16, seed=1)),
                ("open the drawer", episode_arrays(4, 16, seed=2))]
    write_lerobot_v3(tmp_path / "ds", episodes, fps=10)
    demos = read_lerobot(tmp_path / "ds")
    assert [d.instruction for d in demos] == ["open the drawer", "close the drawer", "open the drawer"]
    assert [d.length for d in demos] == [6, 9, 4] and demos[0].cameras == ("agent", "wrist")
    for demo, (_, ep) in zip(demos, episodes, strict=True):
        # x264 at qp 0 in yuv444 is lossless up to the RGB <-> YUV rounding
        assert np.abs(demo.frames("agent").astype(int) - ep["agent"]).max() <= 3
        assert np.abs(demo.frames("wrist", [demo.length - 1]).astype(int) - ep["wrist"][-1:]).max() <= 3
        np.testing.assert_allclose(demo.actions(), ep["actions"], rtol=1e-6)
        np.testing.assert_allclose(demo.robot_states(), ep["robot_states"], rtol=1e-6)
        assert demo.dones()[-1] and not demo.dones()[:-1].any()
    # the same index and frame reader every verb uses
    refs = index_episodes(tmp_path / "ds")
    assert [r.task for r in refs] == [d.instruction for d in demos]
    middle = FrameReader().read(refs[1], [0, 8])
    assert np.abs(middle.astype(int) - episodes[1][1]["agent"][[0, 8]]).max() <= 3


def test_lerobot_v3_image_features_decode_png_bytes(tmp_path):
    episodes = [("pick up the bowl", episode_arrays(5, 16, seed=3))]
    write_lerobot_v3(tmp_path / "ds", episodes, images="image")
    demo = read_lerobot(tmp_path / "ds")[0]
    np.testing.assert_array_equal(demo.frames("agent"), episodes[0][1]["agent"])  # PNG is lossless
    np.testing.assert_array_equal(demo.frames("wrist", [2]), episodes[0][1]["wrist"][[2]])


def test_every_verb_accepts_a_lerobot_folder(tmp_path):
    """embed -> policy data -> prompt frames on a LeRobot v3 folder, as on HDF5."""
    from robomutual.embed import embed_dataset
    from robomutual.encoders import EncoderConfig, MultimodalEncoder
    from robomutual.policy.data import ChunkDataset

    episodes = [("open the drawer", episode_arrays(6, 32, seed=0)), ("close the drawer", episode_arrays(5, 32, seed=1))]
    write_lerobot_v3(tmp_path / "ds", episodes)
    encoder = MultimodalEncoder(EncoderConfig(visual="small-cnn", image_size=32, small_cnn_width=8)).eval()
    emb = embed_dataset(encoder, tmp_path / "ds")
    assert emb.visual.shape[0] == 2 and set(emb.task_names) == {"open the drawer", "close the drawer"}
    data = ChunkDataset.load(tmp_path / "ds", emb, chunk=3, image_size=32)
    assert len(data) == 11 and data.actions.shape == (11, 7) and data.state.shape == (11, 9)


@pytest.mark.parametrize("damage, message", [
    (lambda g: g.__delitem__("obs/agentview_rgb"), "obs/agentview_rgb is missing"),
    (lambda g: (g.__delitem__("obs/eye_in_hand_rgb"), g.create_dataset("obs/eye_in_hand_rgb",
                                                                        data=np.zeros((5, 16, 16, 3), np.float32))),
     "eye_in_hand_rgb must be"),
    (lambda g: (g.__delitem__("actions"), g.create_dataset("actions", data=np.zeros((4, 7)))), "actions has 4 rows"),
    (lambda g: (g.__delitem__("actions"), g.create_dataset("actions", data=np.zeros((5, 7), np.int64))),
     "actions must be a 1-D or 2-D float"),
])
def test_damaged_libero_files_fail_naming_file_and_key(tmp_path, damage, message):
    path = tmp_path / "task_demo.hdf5"
    write_official_libero(path, "x", [5])
    with h5py.File(path, "a") as f:
        damage(f["data/demo_0"])
    with pytest.raises(InputError, match=message) as err:
        read_libero_hdf5(path)
    assert "task_demo.hdf5" in str(err.value)


def test_missing_array_fails_when_read_naming_it(tmp_path):
    path = tmp_path / "task_demo.hdf5"
    write_official_libero(path, "x", [5])
    with h5py.File(path, "a") as f:
        del f["data/demo_0/robot_states"]
    demo = read_libero_hdf5(path).demos[0]  # pretraining needs only frames: opening is fine
    with pytest.raises(InputError, match="demo_0/robot_states is missing"):
        demo.robot_states()


def test_truncated_and_foreign_hdf5_files_fail_clearly(tmp_path):
    path = tmp_path / "task_demo.hdf5"
    write_official_libero(path, "x", [5, 5])
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(InputError, match="not a readable HDF5 file"):
        read_libero_hdf5(path)
    foreign = tmp_path / "other.hdf5"
    with h5py.File(foreign, "w") as f:
        f["images"] = np.zeros(3)
    with pytest.raises(InputError, match="no 'data' group"):
        read_libero_hdf5(foreign)


def _edit_json(path, **changes):
    data = json.loads(path.read_text())
    for k, v in changes.items():
        if v is None:
            data.pop(k)
        else:
            data[k] = v
    path.write_text(json.dumps(data))


def test_lerobot_error_cases_name_the_file_and_key(tmp_path):
    episodes = [("a", episode_arrays(4, 16, seed=0))]
    root = tmp_path / "ds"
    write_lerobot_v3(root, episodes)
    info = root / "meta" / "info.json"
    _edit_json(info, codebase_version="v2.1")
    with pytest.raises(InputError, match=r"codebase_version 'v2\.1' is not supported"):
        read_lerobot(root)
    _edit_json(info, codebase_version="v3.0", fps=None)
    with pytest.raises(InputError, match="'fps' is missing"):
        read_lerobot(root)
    _edit_json(info, fps=10)
    with pytest.raises(InputError, match=re.escape("feature 'observation.state.eef' is missing")):
        read_lerobot(root, state_key="observation.state.eef")
    with pytest.raises(InputError, match=re.escape("--keys.agent=observation.images.top is not among")):
        read_lerobot(root, agent_key="observation.images.top")
    video = root / "videos" / "observation.images.image" / "chunk-000" / "file-000.mp4"
    video.write_bytes(video.read_bytes()[:200])
    with pytest.raises(InputError, match=re.escape("file-000.mp4")):
        read_lerobot(root)[0].frames("agent")
    (root / "meta" / "tasks.parquet").write_bytes(b"not parquet")
    with pytest.raises(InputError, match=re.escape("tasks.parquet is not a readable parquet")):
        read_lerobot(root)


def test_a_folder_of_neither_format_says_what_it_expected(tmp_path):
    with pytest.raises(InputError, match=re.escape("no *.hdf5 episode files and no meta/info.json")):
        open_demos(tmp_path)


def test_a_file_replaced_after_reading_is_read_anew(tmp_path):
    path = tmp_path / "task_demo.hdf5"
    write_official_libero(path, "x", [4])
    before = index_episodes(tmp_path)
    FrameReader().read(before[0], [0])  # opens and keeps a handle
    tmp = tmp_path / "new.partial"
    written = write_official_libero(tmp, "x", [6, 3])
    tmp.replace(path)  # how demo generation finishes a file: an atomic rename
    after = index_episodes(tmp_path)
    assert [r.length for r in after] == [6, 3]
    np.testing.assert_array_equal(FrameReader().read(after[1], [2]), written[1]["agent"][[2]])
