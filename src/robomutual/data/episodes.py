"""Index and read episode files in the LIBERO / robomimic HDF5 layout without loading them whole.

``index_episodes`` lists every demo of every ``*.hdf5`` file in a folder (or of the files given), with its
length, task and instruction; ``FrameReader`` reads chosen frames of one demo, keeping files open per process.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from robomutual.errors import InputError


@dataclass(frozen=True)
class EpisodeRef:
    path: str
    demo: str
    length: int
    task: str
    instruction: str  # the demo's own language_instruction attribute if any, else the file's instruction
    file_instruction: str


def _task_name(path: Path, data: h5py.Group) -> str:
    try:
        task = json.loads(data.attrs.get("env_args", "{}")).get("task")
    except (TypeError, json.JSONDecodeError):
        task = None
    return str(task) if task else path.stem.removesuffix("_demo")


def _instruction(path: Path, data: h5py.Group) -> str:
    raw = data.attrs.get("problem_info")
    if raw is not None:
        try:
            text = json.loads(raw).get("language_instruction")
        except (TypeError, json.JSONDecodeError) as exc:
            raise InputError(f"{path}: data.attrs['problem_info'] is not JSON ({exc})") from exc
        if text:
            return str(text).strip()
    # LIBERO's convention: the file name, less the scene prefix, is the instruction
    stem = path.stem.removesuffix("_demo")
    words = stem.split("_")
    while words and (words[0].isupper() or words[0].startswith("SCENE")):
        words = words[1:]
    return " ".join(words)


def episode_files(source: str | Path | Sequence[str | Path]) -> list[Path]:
    if isinstance(source, str | Path):
        source = Path(source)
        if source.is_dir():
            files = sorted(source.glob("*.hdf5"))
            if not files:
                raise InputError(f"{source} holds no *.hdf5 episode files; generate them with `robomutual demos`")
            return files
        source = [source]
    files = [Path(p) for p in source]
    for f in files:
        if not f.is_file():
            raise FileNotFoundError(f"episode file {f} does not exist")
    return files


def index_episodes(source: str | Path | Sequence[str | Path], image_key: str = "agentview_rgb") -> list[EpisodeRef]:
    """Every demo with at least one frame under ``obs/<image_key>``, in file and demo order."""
    refs: list[EpisodeRef] = []
    for path in episode_files(source):
        try:
            f = h5py.File(path, "r")
        except OSError as exc:
            raise InputError(f"{path} is not a readable HDF5 file ({exc}); it may be truncated: regenerate it") from exc
        with f:
            if "data" not in f:
                raise InputError(f"{path} has no 'data' group: not a LIBERO/robomimic episode file")
            data = f["data"]
            if "complete" in data.attrs and not bool(data.attrs["complete"]):
                raise InputError(f"{path} is marked incomplete (an interrupted write); rerun `robomutual demos`")
            task, file_text = _task_name(path, data), _instruction(path, data)
            demos = sorted((k for k in data if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]))
            for demo in demos:
                key = f"{demo}/obs/{image_key}"
                if key not in data:
                    raise InputError(f"{path}: key data/{key} is missing")
                length = int(data[key].shape[0])
                text = data[demo].attrs.get("language_instruction", file_text)
                refs.append(EpisodeRef(str(path), demo, length, task, str(text), file_text))
    return refs


class FrameReader:
    """Reads frames of indexed demos; one open handle per file and process (safe with DataLoader workers)."""

    def __init__(self, image_key: str = "agentview_rgb") -> None:
        self.image_key = image_key
        self._files: dict[str, h5py.File] = {}
        self._pid = os.getpid()

    def _file(self, path: str) -> h5py.File:
        if os.getpid() != self._pid:  # forked into a worker: handles are not shareable
            self._files, self._pid = {}, os.getpid()
        if path not in self._files:
            self._files[path] = h5py.File(path, "r")
        return self._files[path]

    def read(self, ref: EpisodeRef, indices: Iterable[int]) -> np.ndarray:
        """(len(indices), H, W, 3) uint8 frames, in the order asked (indices must be increasing)."""
        idx = list(indices)
        return self._file(ref.path)[f"data/{ref.demo}/obs/{self.image_key}"][idx]

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files = {}

    def __getstate__(self) -> dict:
        return {"image_key": self.image_key, "_files": {}, "_pid": -1}


class InMemoryFrames:
    """All frames of the indexed demos, read once into memory; the same ``read`` as ``FrameReader``.

    For corpora that fit in RAM (the built-in one is about 2 GB at 96 px) this removes HDF5 decoding from the
    training step, which on a 2-core machine otherwise competes with the model for the CPU.
    """

    def __init__(self, refs: Sequence[EpisodeRef], image_key: str = "agentview_rgb") -> None:
        self.image_key = image_key
        self._frames: dict[tuple[str, str], np.ndarray] = {}
        by_file: dict[str, list[EpisodeRef]] = {}
        for ref in refs:
            by_file.setdefault(ref.path, []).append(ref)
        for path, file_refs in by_file.items():
            with h5py.File(path, "r") as f:
                for ref in file_refs:
                    self._frames[(ref.path, ref.demo)] = f[f"data/{ref.demo}/obs/{image_key}"][:]

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self._frames.values())

    def read(self, ref: EpisodeRef, indices: Iterable[int]) -> np.ndarray:
        return self._frames[(ref.path, ref.demo)][list(indices)]

    def close(self) -> None:
        self._frames = {}
