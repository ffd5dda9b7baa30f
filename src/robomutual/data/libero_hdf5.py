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
from robomutual.errors import InputError

IMAGE_KEYS = {"agent": "obs/agentview_rgb", "wrist": "obs/eye_in_hand_rgb"}
ARRAY_KEYS = ("actions", "robot_states", "dones")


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


def _check_demo(path: Path, demo: str, group: h5py.Group) -> tuple[int, tuple[str, ...]]:
    where = f"{path}: data/{demo}"
    if IMAGE_KEYS["agent"] not in group:
        raise InputError(f"{where}/{IMAGE_KEYS['agent']} is missing (the agent-view images)")
    cameras = tuple(c for c, k in IMAGE_KEYS.items() if k in group)
    length = None
    for camera in cameras:
        ds = group[IMAGE_KEYS[camera]]
        if ds.dtype != np.uint8 or ds.ndim != 4 or ds.shape[-1] != 3:
            raise InputError(f"{where}/{IMAGE_KEYS[camera]} must be (T, H, W, 3) uint8, got {ds.shape} {ds.dtype}")
        length = ds.shape[0] if length is None else length
        if ds.shape[0] != length:
            raise InputError(f"{where}/{IMAGE_KEYS[camera]} has {ds.shape[0]} frames, the agent view {length}")
    for key in ARRAY_KEYS:
        if key not in group:
            continue  # checked when read: pretraining and embedding need only frames
        ds = group[key]
        if ds.shape[0] != length:
            raise InputError(f"{where}/{key} has {ds.shape[0]} rows for {length} frames")
        if key != "dones" and (ds.ndim != 2 or not np.issubdtype(ds.dtype, np.floating)):
            raise InputError(f"{where}/{key} must be a 2-D float array, got {ds.shape} {ds.dtype}")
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
          seed: int | None, file_text: str) -> Demo:
    key = str(path)

    def arrays(kind: str) -> np.ndarray:
        group = _HANDLES.get(key)[f"data/{name}"]
        if kind not in group:
            raise InputError(f"{path}: data/{name}/{kind} is missing")
        values = group[kind][:]
        return values.astype(bool).reshape(-1) if kind == "dones" else values.astype(np.float32)

    def frames(camera: str, indices) -> np.ndarray:
        ds = _HANDLES.get(key)[f"data/{name}/{IMAGE_KEYS[camera]}"]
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


def read_libero_hdf5(path: str | Path) -> TaskDemos:
    """The task, its instruction and its demos (lazy: arrays and frames are read when asked for)."""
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
            length, cameras = _check_demo(path, name, data[name])
            attrs = data[name].attrs
            text = str(attrs.get("language_instruction", instruction))
            seed = int(attrs["seed"]) if "seed" in attrs else None
            demos.append(_demo(path, name, task, text, length, cameras, seed, instruction))
    if not demos:
        raise InputError(f"{path} holds no data/demo_<i> groups")
    return TaskDemos(path, task, instruction, demos)
