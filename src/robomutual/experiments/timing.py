"""A grid session's wall time, as it happens, in the grid folder's ``timing.json``.

Each run of ``robomutual experiment`` is one session: its id, when it started, the machine it ran on (CPU, cores,
torch, GPUs; with Ray or SLURM the driver's: its cells run elsewhere), its launcher, how many cells it finished
and its seconds so far. The record is written when the session starts, after every finished cell and every
``HEARTBEAT_S`` seconds in between (from a background thread), so a session killed midway, in a shared stage or
inside a policy's training, keeps its time to within a heartbeat. An archive merges sessions by id.
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

from robomutual.experiments.layout import write_json
from robomutual.runtime import machine_description

HEARTBEAT_S = 60.0


class SessionTiming:
    """Use as a context manager around the session's work; call ``cell_finished`` for each cell it finishes."""

    def __init__(self, path: Path, cells: int, launcher_info: Callable[[], dict],
                 heartbeat_s: float | None = None) -> None:
        self.path, self.launcher_info = Path(path), launcher_info
        self.heartbeat_s = HEARTBEAT_S if heartbeat_s is None else heartbeat_s
        self.session = {"id": uuid.uuid4().hex, "cells": cells, "started": utc_stamp(),
                        "machine": machine_description(), "cells_finished": 0}
        self._start = time.perf_counter()
        self._lock = threading.Lock()  # the heartbeat thread and the session's own records
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name="grid-timing", daemon=True)

    def record(self, key: str = "last_seen", finished_cell: bool = False) -> None:
        """Write this session's time so far, stamped under ``key`` (last_seen | last_cell | finished | stopped)."""

        with self._lock:
            self.session["cells_finished"] += finished_cell
            # the launcher's account so far (Ray counts the workers it has started)
            self.session.update(self.launcher_info())
            self.session["seconds"] = time.perf_counter() - self._start
            self.session[key] = utc_stamp()
            # read again each time: an import merges the archive's sessions into the file meanwhile
            timing = json.loads(self.path.read_text()) if self.path.is_file() else {"sessions": []}
            others = [s for s in timing["sessions"] if s.get("id") != self.session["id"]]
            write_json(self.path, {**timing, "sessions": [*others, self.session]})

    def cell_finished(self, result: dict | None = None) -> None:
        self.record("last_cell", finished_cell=True)

    def merge(self, source: Path) -> None:
        """Merge another timing.json's sessions (an archive's) into the file, under the lock the heartbeat
        writes with: neither write loses the other's."""
        with self._lock:
            merge_timing(source, self.path)

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            try:
                self.record()
            except Exception as exc:  # a full disk or an unreadable file must not end the heartbeat, nor the grid
                print(f"[experiment] warning: could not record the session's time in {self.path}: {exc!r}",
                      flush=True)

    def __enter__(self) -> SessionTiming:
        self.record()
        self._thread.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self._stop.set()
        self._thread.join()
        # an error or Ctrl-C ends the session too: its time counts, stamped "stopped" instead of "finished"
        if exc_type is None:
            self.record("finished")
            return
        try:
            self.record("stopped")
        except Exception as error:  # the session's own error is the one to see
            print(f"[experiment] warning: could not record the session's time in {self.path}: {error!r}",
                  flush=True)


def merge_timing(source: Path, target: Path) -> None:
    """The grid sessions of ``source``'s timing.json join ``target``'s, each once: a session (by its id) archived
    while it ran is replaced by its later record, which has more cells and seconds."""
    if not source.is_file():
        return
    sessions = json.loads(target.read_text())["sessions"] if target.is_file() else []
    for session in json.loads(source.read_text())["sessions"]:
        same = [i for i, s in enumerate(sessions) if s == session or ("id" in session and s.get("id") == session["id"])]
        if not same:
            sessions.append(session)
        elif session.get("seconds", 0) > sessions[same[0]].get("seconds", 0):
            sessions[same[0]] = session
    write_json(target, {"sessions": sessions})


def utc_stamp() -> str:
    """Now, in UTC and saying so: a grid resumed across machines sorts its runs by these stamps, and machines'
    local times differ (older stamps carry no zone; results/builtin_cpu's were written on UTC machines)."""
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
