"""Index and read episodes of any supported format without loading them whole.

Formats: a folder of (or a list of) LIBERO / robomimic ``*.hdf5`` files, ours or the official ones
(``libero_hdf5``), and a LeRobotDataset v3 folder, the one holding ``meta/info.json`` (``lerobot_v3``).
``index_episodes`` lists every demo with its length, task and instruction; ``demo_for`` gives the lazy ``Demo``
behind an index entry; ``FrameReader`` reads chosen frames. Every verb that takes ``--dataset`` goes through here,
with the dataset's keys (``robomutual.data.keys.DataKeys``: which cameras, state, action and instruction to read).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from robomutual.data.demo import Demo
from robomutual.data.keys import DEFAULT_KEYS, DataKeys
from robomutual.data.lerobot_v3 import is_lerobot_root, read_lerobot
from robomutual.data.libero_hdf5 import close_handles, read_libero_hdf5
from robomutual.errors import InputError


@dataclass(frozen=True)
class EpisodeRef:
    path: str  # the HDF5 file, or the LeRobot dataset folder
    demo: str
    length: int
    task: str
    instruction: str  # the demo's own language_instruction attribute if any, else the file's instruction
    file_instruction: str
    keys: DataKeys = DEFAULT_KEYS  # how the demo is read (cameras, state, action, instruction, orientation)

    @property
    def name(self) -> str:
        return demo_name(self.path, self.demo)


def demo_name(path: str | Path, demo: str) -> str:
    """``<file>:<demo>``: a demo's name in embedding files, goal banks, prompt checks and evaluation records."""
    return f"{Path(path).name}:{demo}"


# Demos opened in this process, by (source, name, keys): index entries are plain data (picklable into workers),
# and each process re-opens a source the first time it needs it.
_OPENED: dict[tuple[str, str, DataKeys], Demo] = {}


def episode_files(source: str | Path | Sequence[str | Path]) -> list[Path]:
    if isinstance(source, str | Path):
        source = Path(source)
        if source.is_dir():
            files = sorted(source.glob("*.hdf5"))
            if not files:
                raise InputError(f"{source} holds no *.hdf5 episode files and no meta/info.json (LeRobotDataset); "
                                 "generate demos with `robomutual demos`")
            return files
        source = [source]
    files = [Path(p) for p in source]
    for f in files:
        if not f.is_file():
            raise FileNotFoundError(f"episode file {f} does not exist")
    return files


def dataset_format(source: str | Path | Sequence[str | Path]) -> str:
    """lerobot (a LeRobotDataset v3 folder) or hdf5 (HDF5 episode files): what a set of keys names depends on it."""
    return "lerobot" if isinstance(source, str | Path) and is_lerobot_root(source) else "hdf5"


def _rotated(demo: Demo) -> Demo:
    """The same demo with every frame turned by 180 degrees as it is read."""
    read = demo._frames
    return replace(demo, _frames=lambda camera, indices: np.ascontiguousarray(read(camera, indices)[:, ::-1, ::-1]))


def _open_source(path: str | Path, keys: DataKeys = DEFAULT_KEYS) -> list[Demo]:
    if is_lerobot_root(path):
        demos = read_lerobot(path, agent_key=keys.agent, wrist_key=keys.wrist, state_key=keys.state,
                             action_key=keys.action, instruction_key=keys.instruction)
    else:
        demos = read_libero_hdf5(path, keys).demos
    if keys.rotate180:
        demos = [_rotated(d) for d in demos]
    for d in demos:
        _OPENED[(d.source, d.name, keys)] = d
    return demos


def open_demos(source: str | Path | Sequence[str | Path], keys: DataKeys = DEFAULT_KEYS) -> list[Demo]:
    """Every demo of ``source`` (HDF5 files, a folder of them, or a LeRobot v3 folder), in file and demo order,
    read with ``keys``."""
    if isinstance(source, str | Path) and is_lerobot_root(source):
        return _open_source(source, keys)
    return [d for f in episode_files(source) for d in _open_source(f, keys)]


def index_episodes(source: str | Path | Sequence[str | Path], keys: DataKeys = DEFAULT_KEYS) -> list[EpisodeRef]:
    """Every demo of ``source``, in file and demo order."""
    return [EpisodeRef(d.source, d.name, d.length, d.task, d.instruction, d.file_instruction, keys)
            for d in open_demos(source, keys)]


def demo_for(ref: EpisodeRef) -> Demo:
    key = (str(Path(ref.path)), ref.demo, ref.keys)
    if key not in _OPENED:
        _open_source(ref.path, ref.keys)
    if key not in _OPENED:
        raise InputError(f"{ref.path} has no demo {ref.demo} any more; re-index the dataset")
    return _OPENED[key]


class FrameReader:
    """Reads frames of indexed demos of one camera (agent | wrist); safe in DataLoader workers."""

    def __init__(self, camera: str = "agent") -> None:
        self.camera = camera

    def read(self, ref: EpisodeRef, indices: Iterable[int]) -> np.ndarray:
        """(len(indices), H, W, 3) uint8 frames, in the order asked."""
        return demo_for(ref).frames(self.camera, list(indices))

    def close(self) -> None:
        close_handles()


class InMemoryFrames:
    """All frames of the indexed demos, read once into memory; the same ``read`` as ``FrameReader``.

    For corpora that fit in RAM (the built-in one is about 2 GB at 96 px) this removes HDF5 decoding from the
    training step, which on a 2-core machine otherwise competes with the model for the CPU.
    """

    def __init__(self, refs: Sequence[EpisodeRef], camera: str = "agent") -> None:
        self._frames = {(r.path, r.demo): demo_for(r).frames(camera) for r in refs}

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self._frames.values())

    def read(self, ref: EpisodeRef, indices: Iterable[int]) -> np.ndarray:
        return self._frames[(ref.path, ref.demo)][list(indices)]

    def close(self) -> None:
        self._frames = {}
