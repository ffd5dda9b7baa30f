"""LIBERO / robomimic HDF5 files (the official LIBERO datasets, and the files ``robomutual demos`` writes).

    task = read_libero_hdf5("libero_goal/open_the_middle_drawer_of_the_cabinet_demo.hdf5")
    task.instruction, len(task.demos)
    demo = task.demos[0]; demo.actions(); demo.frames("wrist", [0, -1])

Layout: data/demo_i/{actions (T,A), dones (T,), robot_states (T,S), obs/agentview_rgb (T,H,W,3) uint8,
obs/eye_in_hand_rgb (optional: the corpus files have one camera)}; data.attrs problem_info (JSON with
language_instruction), env_args (JSON; ours add "task"). Every key and dtype is checked when the file is opened,
so a foreign or damaged file fails there, naming the file and the key, not deep inside training.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from robomutual.data.demo import Demo
from robomutual.data.keys import DEFAULT_KEYS, NO_CAMERA, DataKeys
from robomutual.errors import InputError

IMAGE_KEYS = {"agent": "obs/agentview_rgb", "wrist": "obs/eye_in_hand_rgb"}
ARRAY_KEYS = ("actions", "robot_states", "dones")


def hdf5_layout(keys: DataKeys) -> tuple[dict[str, str], dict[str, str], bool]:
    """(camera role -> path, array kind -> path, whether the wrist camera is required) under data/demo_i."""
    images = {"agent": keys.agent or IMAGE_KEYS["agent"]}
    if keys.wrist != NO_CAMERA:
        images["wrist"] = keys.wrist or IMAGE_KEYS["wrist"]
    arrays = {"actions": keys.action or "actions", "robot_states": keys.state or "robot_states", "dones": "dones"}
    return images, arrays, keys.wrist not in (None, NO_CAMERA)


@dataclass
class TaskDemos:
    path: Path
    task: str
    instruction: str
    demos: list[Demo]


def file_task_name(path: Path, data: h5py.Group) -> str:
    try:
        task = json.loads(data.attrs.get("env_args", "{}")).get("task")
    except (TypeError, json.JSONDecodeError, AttributeError):
        task = None
    return str(task) if task else path.stem.removesuffix("_demo")


def file_instruction(path: Path, data: h5py.Group) -> str:
    """problem_info's language_instruction, else LIBERO's convention: the file name less its scene prefix."""
    raw = data.attrs.get("problem_info")
    if raw is not None:
        try:
            text = json.loads(raw).get("language_instruction")
        except (TypeError, json.JSONDecodeError, AttributeError) as exc:
            raise InputError(f"{path}: data.attrs['problem_info'] is not a JSON object ({exc})") from exc
        if text:
            return str(text).strip()
    words = path.stem.removesuffix("_demo").split("_")
    while words and (words[0].isupper() or words[0].startswith("SCENE")):
        words = words[1:]
    return " ".join(words)


def _group_keys(group: h5py.Group) -> list[str]:
    """Every dataset path under ``group`` (for error messages that name what a file does have)."""
    found: list[str] = []
    group.visititems(lambda name, obj: found.append(name) if isinstance(obj, h5py.Dataset) else None)
    return found


def _check_demo(path: Path, demo: str, group: h5py.Group, keys: DataKeys = DEFAULT_KEYS) -> tuple[int, tuple[str, ...]]:
    where = f"{path}: data/{demo}"
    images, arrays, wrist_required = hdf5_layout(keys)
    for camera, flag in (("agent", keys.agent), ("wrist", keys.wrist if wrist_required else None)):
        if camera in images and images[camera] not in group and (camera == "agent" or flag):
            raise InputError(f"{where}/{images[camera]} is missing (the {camera}-view images); name it with "
                             f"--keys.{camera}=<path> (the demo holds {_group_keys(group)})")
    cameras = tuple(c for c, k in images.items() if k in group)
    length = None
    for camera in cameras:
        ds = group[images[camera]]
        if ds.dtype != np.uint8 or ds.ndim != 4 or ds.shape[-1] != 3:
            raise InputError(f"{where}/{images[camera]} must be (T, H, W, 3) uint8, got {ds.shape} {ds.dtype}")
        length = ds.shape[0] if length is None else length
        if ds.shape[0] != length:
            raise InputError(f"{where}/{images[camera]} has {ds.shape[0]} frames, the agent view {length}")
    for kind, key in arrays.items():
        if key not in group:
            continue  # checked when read: pretraining and embedding need only frames
        ds = group[key]
        if ds.shape[0] != length:
            raise InputError(f"{where}/{key} has {ds.shape[0]} rows for {length} frames")
        if kind != "dones" and (ds.ndim not in (1, 2) or not np.issubdtype(ds.dtype, np.floating)):
            raise InputError(f"{where}/{key} must be a 1-D or 2-D float array, got {ds.shape} {ds.dtype}")
    if not length:
        raise InputError(f"{where} has no frames")
    return int(length), cameras


class _Handles:
    """One open handle per file and process (DataLoader workers fork: handles are not shareable)."""

    def __init__(self) -> None:
        self.files: dict[str, h5py.File] = {}
        self.pid = os.getpid()

    def get(self, path: str) -> h5py.File:
        if os.getpid() != self.pid:
            self.files, self.pid = {}, os.getpid()
        if path not in self.files:
            self.files[path] = open_hdf5(Path(path))
        return self.files[path]


    def close(self) -> None:
        for f in self.files.values():
            f.close()
        self.files = {}

    def drop(self, path: str) -> None:
        """Forget ``path``'s handle: a file replaced since it was opened is read anew."""
        handle = self.files.pop(path, None)
        if handle is not None:
            handle.close()


_HANDLES = _Handles()


def close_handles() -> None:
    """Close the files this process holds open (they reopen when read again)."""
    _HANDLES.close()


def open_hdf5(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"{path} is not a readable HDF5 file ({exc}); it may be truncated: regenerate or "
                         "re-download it") from exc


def _demo(path: Path, name: str, task: str, instruction: str, length: int, cameras: tuple[str, ...],
          seed: int | None, file_text: str, keys: DataKeys = DEFAULT_KEYS) -> Demo:
    key = str(path)
    images, array_paths, _ = hdf5_layout(keys)

    def arrays(kind: str) -> np.ndarray:
        group = _HANDLES.get(key)[f"data/{name}"]
        where = array_paths[kind]
        if where not in group:
            flag = {"actions": " (name it with --keys.action=<path>)",
                    "robot_states": " (name it with --keys.state=<path>)"}.get(kind, "")
            raise InputError(f"{path}: data/{name}/{where} is missing{flag}; the demo holds {_group_keys(group)}")
        values = group[where][:]
        if kind != "dones" and values.ndim == 1:
            values = values[:, None]  # a scalar per step (a gripper width) is a 1-d vector per step
        return values.astype(bool).reshape(-1) if kind == "dones" else values.astype(np.float32)

    def frames(camera: str, indices) -> np.ndarray:
        ds = _HANDLES.get(key)[f"data/{name}/{images[camera]}"]
        if indices is None:
            return ds[:]
        idx = [i % length for i in indices]  # -1 is the last frame, as in numpy
        order = np.argsort(idx, kind="stable")
        unique, inverse = np.unique(np.asarray(idx)[order], return_inverse=True)
        out = ds[unique.tolist()][inverse]  # h5py reads only increasing, unique indices
        result = np.empty_like(out)
        result[order] = out
        return result

    return Demo(key, name, task, instruction, length, cameras, arrays, frames, seed, file_text)


def read_libero_hdf5(path: str | Path, keys: DataKeys = DEFAULT_KEYS) -> TaskDemos:
    """The task, its instruction and its demos (lazy: arrays and frames are read when asked for), read with
    ``keys`` (image and array paths under data/demo_i, and the demo attribute holding the instruction)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"episode file {path} does not exist")
    _HANDLES.drop(str(path))
    with open_hdf5(path) as f:
        if "data" not in f:
            raise InputError(f"{path} has no 'data' group: not a LIBERO/robomimic episode file")
        data = f["data"]
        if "complete" in data.attrs and not bool(data.attrs["complete"]):
            raise InputError(f"{path} is marked incomplete (an interrupted write); rerun `robomutual demos`")
        task, instruction = file_task_name(path, data), file_instruction(path, data)
        names = [k for k in data if k.startswith("demo_")]
        try:
            names.sort(key=lambda k: int(k.split("_")[1]))
        except ValueError as exc:
            raise InputError(f"{path}: demo groups must be named demo_<number>, found {sorted(names)[:5]}") from exc
        demos = []
        for name in names:
            length, cameras = _check_demo(path, name, data[name], keys)
            attrs = data[name].attrs
            if keys.instruction is not None and keys.instruction not in attrs:
                raise InputError(f"{path}: data/{name} has no attribute {keys.instruction!r} (--keys.instruction); "
                                 f"its attributes: {sorted(attrs)}")
            text = str(attrs.get(keys.instruction or "language_instruction", instruction)).strip()
            seed = int(attrs["seed"]) if "seed" in attrs else None
            demos.append(_demo(path, name, task, text, length, cameras, seed, instruction, keys))
    if not demos:
        raise InputError(f"{path} holds no data/demo_<i> groups")
    return TaskDemos(path, task, instruction, demos)
