"""Writing episode files in the LIBERO / robomimic HDF5 layout.

One file per task::

    data/                       attrs: env_name, problem_info (JSON: language_instruction), bddl_file_name,
                                       env_args (JSON), num_demos, total, complete
    data/demo_<i>/              attrs: num_samples, init_state, seed [, language_instruction, camera]
        actions      (T, A) float32      dones   (T,) uint8      rewards (T,) float32
        states       (T, S) float64      robot_states (T, 4) float32 (hand xyz + gripper opening)
        obs/agentview_rgb   (T, H, W, 3) uint8   (upright, as MetaWorldTaskEnv returns it)
        obs/eye_in_hand_rgb (T, H, W, 3) uint8   (absent in the encoder corpus, which has one camera)
        obs/ee_pos (T, 3) float32, obs/gripper_states (T, 1) float32, obs/joint_states (T, 7) float32

Files are written under a temporary name and renamed when complete, and ``data.attrs["complete"]`` is set
last, so a killed run never leaves a file that looks finished.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

IMAGE_KEYS = {"agentview": "agentview_rgb", "wrist": "eye_in_hand_rgb"}


@dataclass
class Episode:
    """One recorded episode: per-step arrays, stacked on ``finish``."""

    seed: int
    frames: dict[str, list[np.ndarray]] = field(default_factory=dict)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    robot_states: list[np.ndarray] = field(default_factory=list)
    joint_states: list[np.ndarray] = field(default_factory=list)
    success: bool = False
    attrs: dict[str, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.actions)


class EpisodeFileWriter:
    """Streams episodes of one task into ``path`` (atomically: ``path`` appears only on ``close``)."""

    def __init__(self, path: Path, env_name: str, instruction: str, env_args: dict) -> None:
        self.path = Path(path)
        self.tmp_path = self.path.with_name(self.path.name + ".partial")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.tmp_path.exists():
            self.tmp_path.unlink()  # left by a killed run: start this task over
        self._file = h5py.File(self.tmp_path, "w")
        data = self._file.create_group("data")
        data.attrs["env_name"] = env_name
        data.attrs["problem_info"] = json.dumps({"language_instruction": instruction, "problem_name": env_name})
        data.attrs["bddl_file_name"] = ""
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["complete"] = False
        self._data = data
        self.num_demos = 0
        self.total = 0

    def add(self, ep: Episode) -> None:
        g = self._data.create_group(f"demo_{self.num_demos}")
        n = len(ep)
        g.attrs["num_samples"] = n
        g.attrs["seed"] = ep.seed
        g.attrs["init_state"] = ep.states[0]
        for key, value in ep.attrs.items():
            g.attrs[key] = value
        dones = np.zeros(n, dtype=np.uint8)
        dones[-1] = 1
        g.create_dataset("actions", data=np.stack(ep.actions).astype(np.float32))
        g.create_dataset("dones", data=dones)
        g.create_dataset("rewards", data=np.asarray(ep.rewards, dtype=np.float32))
        g.create_dataset("states", data=np.stack(ep.states).astype(np.float64))
        robot = np.stack(ep.robot_states).astype(np.float32)
        g.create_dataset("robot_states", data=robot)
        obs = g.create_group("obs")
        for name, frames in ep.frames.items():
            stack = np.stack(frames)
            # one chunk per 8 frames: readers fetch a frame or two at a time, gzip+shuffle halves the size
            obs.create_dataset(IMAGE_KEYS[name], data=stack, chunks=(min(8, n), *stack.shape[1:]),
                               compression="gzip", compression_opts=4, shuffle=True)
        obs.create_dataset("ee_pos", data=robot[:, :3])
        obs.create_dataset("gripper_states", data=robot[:, 3:4])
        obs.create_dataset("joint_states", data=np.stack(ep.joint_states).astype(np.float32))
        self.num_demos += 1
        self.total += n

    def close(self) -> Path:
        self._data.attrs["num_demos"] = self.num_demos
        self._data.attrs["total"] = self.total
        self._data.attrs["complete"] = True
        self._file.flush()
        self._file.close()
        os.replace(self.tmp_path, self.path)
        return self.path

    def abort(self) -> None:
        self._file.close()
        self.tmp_path.unlink(missing_ok=True)


def complete_demo_count(path: Path) -> int | None:
    """Number of demos of a finished episode file; None if ``path`` is missing or unfinished."""
    if not Path(path).is_file():
        return None
    try:
        with h5py.File(path, "r") as f:
            data = f["data"]
            return int(data.attrs.get("num_demos", -1)) if bool(data.attrs.get("complete", False)) else None
    except (OSError, KeyError):
        return None


def recorded_env_args(path: Path) -> dict | None:
    """The ``env_args`` a file was written with (None if it records none)."""
    with h5py.File(path, "r") as f:
        raw = f["data"].attrs.get("env_args")
    return None if raw is None else json.loads(raw)


def is_complete(path: Path, num_demos: int | None = None) -> bool:
    """True when ``path`` is a finished episode file (with ``num_demos`` demos, when given)."""
    if not Path(path).is_file():
        return False
    try:
        with h5py.File(path, "r") as f:
            data = f["data"]
            done = bool(data.attrs.get("complete", False))
            return done and (num_demos is None or int(data.attrs.get("num_demos", -1)) == num_demos)
    except (OSError, KeyError):
        return False
