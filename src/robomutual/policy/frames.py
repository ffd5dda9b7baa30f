"""Where the policy's training frames live: in memory, or in a file read row by row (``--frame_store=disk``).

``ChunkDataset`` holds every training frame of a view at the policy's image size. For the built-in suite that is
about 0.6 GB and an in-memory array is fastest; a real LeRobot dataset is tens of GB. ``DiskFrames`` keeps the
resized frames in one flat uint8 file and reads the rows a batch asks for with ``os.pread``: the frames' share of the
process's resident memory is one batch, whatever the dataset's size (per-frame state, actions and chunk rows, a few
hundred bytes a frame, stay in memory, as do a frozen tower's cached features). While the file fits the kernel's
page cache (not the process's memory, and given back under pressure) a read costs about 3x an array gather,
nothing beside a training step; data bigger than RAM reads from the disk, one row at a time (not measured). The file
is written once, demo by demo, so building it never holds more than one demo either.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from robomutual.errors import InputError

FRAME_STORES = ("memory", "disk")


class DiskFrames:
    """(N, H, W, 3) uint8 rows in a file; indexing (int, slice, int or bool array) reads just those rows."""

    def __init__(self, path: str | Path, frame_shape: tuple[int, ...], rows: int) -> None:
        self.path, self.frame_shape, self.rows = Path(path), tuple(frame_shape), int(rows)
        self.row_bytes = int(np.prod(self.frame_shape))
        size = self.path.stat().st_size
        if size != self.rows * self.row_bytes:
            raise InputError(f"{self.path} holds {size} bytes, not {self.rows} frames of {self.frame_shape}: it was "
                             "written by another run or cut short; delete it and train again")
        self._fd: int | None = None
        self._pid = -1

    # a file descriptor is per process: DataLoader workers and DDP ranks reopen the file
    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in ("_fd", "_pid")}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state, _fd=None, _pid=-1)

    def _file(self) -> int:
        if self._fd is None or self._pid != os.getpid():
            self._fd, self._pid = os.open(self.path, os.O_RDONLY), os.getpid()
        return self._fd

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.rows, *self.frame_shape)

    @property
    def nbytes(self) -> int:
        return self.rows * self.row_bytes

    def __len__(self) -> int:
        return self.rows

    def _rows(self, index) -> np.ndarray:
        if isinstance(index, slice):
            return np.arange(self.rows)[index]
        rows = np.asarray(index)
        if rows.dtype == bool:
            if rows.shape != (self.rows,):
                raise IndexError(f"a boolean index of shape {rows.shape} for {self.rows} frames")
            return np.flatnonzero(rows)
        rows = rows.astype(np.int64).reshape(-1)
        rows = np.where(rows < 0, rows + self.rows, rows)
        if rows.size and (rows.min() < 0 or rows.max() >= self.rows):
            raise IndexError(f"frame rows {rows.min()}..{rows.max()} outside 0..{self.rows - 1}")
        return rows

    def __getitem__(self, index) -> np.ndarray:
        if isinstance(index, int | np.integer):
            return self[[int(index)]][0]
        rows = self._rows(index)
        out = np.empty((len(rows), *self.frame_shape), dtype=np.uint8)
        flat = out.reshape(len(rows), -1)
        fd = self._file()
        i = 0
        while i < len(rows):  # one read per run of consecutive rows (a slice is one read)
            j = i + 1
            while j < len(rows) and rows[j] == rows[j - 1] + 1:
                j += 1
            buffer = os.pread(fd, (j - i) * self.row_bytes, int(rows[i]) * self.row_bytes)
            flat[i:j] = np.frombuffer(buffer, dtype=np.uint8).reshape(j - i, -1)
            i = j
        return out

    def close(self) -> None:
        if self._fd is not None and self._pid == os.getpid():
            os.close(self._fd)
        self._fd = None


class DiskFramesWriter:
    """Appends frames of one shape to a new file; ``close`` returns the ``DiskFrames`` that reads them."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self.frame_shape: tuple[int, ...] | None = None
        self.rows = 0

    def append(self, frames: np.ndarray) -> None:
        if frames.dtype != np.uint8 or frames.ndim != 4:
            raise InputError(f"frames must be uint8 (T, H, W, 3), got {frames.dtype} {frames.shape}")
        if self.frame_shape is None:
            self.frame_shape = tuple(frames.shape[1:])
        if tuple(frames.shape[1:]) != self.frame_shape:
            raise InputError(f"frames of shape {frames.shape[1:]} after frames of shape {self.frame_shape}")
        self._file.write(np.ascontiguousarray(frames).tobytes())
        self.rows += len(frames)

    def close(self) -> DiskFrames:
        # written through to the disk now, while loading: otherwise the kernel's writeback of the whole file runs
        # during the first minutes of training and takes CPU from it (measured: 76 -> 133 samples/s over 40 steps)
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        if self.frame_shape is None:
            raise InputError(f"no frames were written to {self.path}")
        return DiskFrames(self.path, self.frame_shape, self.rows)
