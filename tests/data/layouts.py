"""Writers of datasets in the exact official layouts, for reader tests: LIBERO's HDF5 and LeRobotDataset v3."""

from __future__ import annotations

import io
import json
from pathlib import Path

import h5py
import numpy as np


def episode_arrays(length: int, size: int = 16, seed: int = 0, action_dim: int = 7, state_dim: int = 9) -> dict:
    """Frames with a block whose position encodes the frame index (so order mistakes show), actions, states."""
    rng = np.random.default_rng(seed)
    agent = np.zeros((length, size, size, 3), np.uint8)
    wrist = np.zeros((length, size, size, 3), np.uint8)
    for t in range(length):
        agent[t, :, :] = (30, 60 + 10 * seed, 90)
        agent[t, (t * 3) % (size - 4):(t * 3) % (size - 4) + 4, 2:8] = (250, 250, 250)
        wrist[t] = 255 - agent[t]
    return {"agent": agent, "wrist": wrist,
            "actions": rng.uniform(-1, 1, (length, action_dim)).astype(np.float64),
            "robot_states": rng.normal(size=(length, state_dim)).astype(np.float64)}


def write_official_libero(path: Path, instruction: str | None, lengths: list[int], size: int = 16) -> list[dict]:
    """A task file as LIBERO ships it (libero_goal / libero_10 ...): float64 arrays, 79-d states, no env_args task."""
    episodes = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = "Libero_Tabletop_Manipulation"
        if instruction is not None:
            data.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation",
                                                     "domain_name": "robosuite", "language_instruction": instruction})
        data.attrs["bddl_file_name"] = f"chiliocosm/bddl_files/libero_goal/{path.stem}.bddl"
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation",
                                             "problem_name": "libero_tabletop_manipulation",
                                             "bddl_file": "x.bddl", "env_kwargs": {"camera_heights": 128}})
        data.attrs["num_demos"] = len(lengths)
        data.attrs["total"] = sum(lengths)
        for i, n in enumerate(lengths):
            ep = episode_arrays(n, size, seed=i)
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = n
            g.attrs["init_state"] = np.zeros(79)
            g.attrs["model_file"] = "<mujoco/>"
            g["actions"] = ep["actions"]
            dones = np.zeros(n, np.uint8)
            dones[-1] = 1
            g["dones"], g["rewards"] = dones, dones.astype(np.uint8)
            g["states"] = np.zeros((n, 79))
            g["robot_states"] = ep["robot_states"]
            obs = g.create_group("obs")
            obs["agentview_rgb"], obs["eye_in_hand_rgb"] = ep["agent"], ep["wrist"]
            obs["gripper_states"] = np.zeros((n, 2))
            obs["joint_states"] = np.zeros((n, 7))
            obs["ee_states"] = np.zeros((n, 6))
            obs["ee_pos"], obs["ee_ori"] = np.zeros((n, 3)), np.zeros((n, 3))
            episodes.append(ep)
    return episodes


def _png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="PNG")
    return buffer.getvalue()


def _write_video(path: Path, frames: np.ndarray, fps: int) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "yuv444p"
        stream.options = {"qp": "0", "g": "2"}  # lossless in YUV, a keyframe every 2 frames (seeks are exact)
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def write_lerobot_v3(root: Path, episodes: list[tuple[str, dict]], fps: int = 10, images: str = "video",
                     camera_keys: tuple[str, ...] = ("observation.images.image", "observation.images.wrist_image"),
                     version: str = "v3.0", camera_sources: tuple[str, ...] = ("agent", "wrist"),
                     state_key: str = "observation.state", action_key: str = "action") -> None:
    """A LeRobotDataset v3 folder: all episodes in one data file and, per camera, one mp4 (or PNG bytes).
    ``camera_sources`` says which episode array each camera key shows (agent | wrist), one per key."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    tasks = list(dict.fromkeys(task for task, _ in episodes))
    size = episodes[0][1]["agent"].shape[1]
    camera_feature = {"dtype": images, "shape": [size, size, 3], "names": ["height", "width", "channel"]}
    info = {"codebase_version": version, "robot_type": "panda", "total_episodes": len(episodes),
            "total_frames": sum(len(e["actions"]) for _, e in episodes), "total_tasks": len(tasks),
            "chunks_size": 1000, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": {**{key: camera_feature for key in camera_keys},
                         state_key: {"dtype": "float32", "shape": [episodes[0][1]["robot_states"].shape[1]]},
                         action_key: {"dtype": "float32", "shape": [episodes[0][1]["actions"].shape[1]]},
                         "timestamp": {"dtype": "float32", "shape": [1]},
                         "frame_index": {"dtype": "int64", "shape": [1]},
                         "episode_index": {"dtype": "int64", "shape": [1]},
                         "index": {"dtype": "int64", "shape": [1]},
                         "task_index": {"dtype": "int64", "shape": [1]}}}
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    # tasks.parquet as lerobot writes it: a pandas frame indexed by the task string
    pq.write_table(pa.table({"task_index": list(range(len(tasks))), "__index_level_0__": tasks}),
                   root / "meta" / "tasks.parquet")
    frames_rows, episode_rows, offset = [], [], 0
    for e, (task, ep) in enumerate(episodes):
        n = len(ep["actions"])
        for t in range(n):
            row = {"index": offset + t, "episode_index": e, "frame_index": t, "timestamp": t / fps,
                   "task_index": tasks.index(task), action_key: ep["actions"][t].astype(np.float32).tolist(),
                   state_key: ep["robot_states"][t].astype(np.float32).tolist()}
            if images == "image":
                for key, camera in zip(camera_keys, camera_sources, strict=True):
                    row[key] = {"bytes": _png(ep[camera][t]), "path": None}
            frames_rows.append(row)
        meta = {"episode_index": e, "tasks": [task], "length": n, "data/chunk_index": 0, "data/file_index": 0,
                "dataset_from_index": offset, "dataset_to_index": offset + n}
        if images == "video":
            for key in camera_keys:
                meta |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                         f"videos/{key}/from_timestamp": offset / fps, f"videos/{key}/to_timestamp": (offset + n) / fps}
        episode_rows.append(meta)
        offset += n
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(frames_rows), root / "data" / "chunk-000" / "file-000.parquet")
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    if images == "video":
        for key, camera in zip(camera_keys, camera_sources, strict=True):
            _write_video(root / "videos" / key / "chunk-000" / "file-000.mp4",
                         np.concatenate([ep[camera] for _, ep in episodes]), fps)
