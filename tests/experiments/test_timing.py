"""A grid session's time in timing.json: written at start, by heartbeat, after each cell, and when it ends."""

from __future__ import annotations

import datetime
import json
import time

import pytest

from robomutual.experiments.timing import SessionTiming


def _sessions(path):
    return json.loads(path.read_text())["sessions"]


def test_a_session_killed_between_cells_keeps_its_time_to_within_a_heartbeat(tmp_path, local_time_not_utc):
    path = tmp_path / "timing.json"
    path.write_text(json.dumps({"sessions": [{"id": "earlier", "seconds": 5.0}]}))
    with SessionTiming(path, cells=3, launcher_info=lambda: {"launcher": "local", "workers": 1},
                       heartbeat_s=0.05) as timing:
        entered = time.perf_counter()  # the session's clock started before this
        # a long shared stage or policy: no cell finishes. Wait for the heartbeat's write rather than a fixed
        # time: on a loaded machine (a grid running beside the tests) the thread may be late by more than 0.15 s
        deadline = time.monotonic() + 30
        while _sessions(path)[-1].get("seconds", 0) < 0.25 and time.monotonic() < deadline:
            time.sleep(0.05)
        earlier, now = _sessions(path)  # what a SIGKILL here would leave
        assert earlier == {"id": "earlier", "seconds": 5.0}
        assert now["id"] == timing.session["id"] and now["cells_finished"] == 0 and now["seconds"] >= 0.25
        assert "last_seen" in now and "finished" not in now and now["launcher"] == "local"
        timing.cell_finished({"id": "a"})
        assert _sessions(path)[-1]["cells_finished"] == 1 and "last_cell" in _sessions(path)[-1]
        inside = time.perf_counter() - entered
    last = _sessions(path)[-1]
    # the final record covers the whole session: at least the time this block spent inside it (>= 0.25 s)
    assert "finished" in last and last["seconds"] >= inside and len(_sessions(path)) == 2
    # stamps in UTC, saying so, whatever the machine's zone: runs from several machines sort by them
    for key in ("started", "finished"):
        _assert_utc_now(last[key])


def test_a_worker_stamps_its_start_in_utc(local_time_not_utc):
    from robomutual.experiments.group_task import worker_info

    _assert_utc_now(worker_info("local")["started"])


def _assert_utc_now(stamp: str) -> None:
    assert time.localtime().tm_hour != time.gmtime().tm_hour  # the test means something only here
    stamped = datetime.datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S UTC").replace(tzinfo=datetime.UTC)
    assert abs((datetime.datetime.now(datetime.UTC) - stamped).total_seconds()) < 60


def test_an_error_ends_the_session_stamped_stopped_and_keeps_sessions_written_meanwhile(tmp_path):
    path = tmp_path / "timing.json"
    with pytest.raises(RuntimeError), SessionTiming(path, 2, dict, heartbeat_s=60) as timing:
        # an import merges the archive's sessions into the file while this session runs
        path.write_text(json.dumps({"sessions": [*_sessions(path), {"id": "archived", "seconds": 99.0}]}))
        timing.cell_finished()
        raise RuntimeError("a cell failed")
    sessions = {s["id"]: s for s in _sessions(path)}
    mine = sessions[timing.session["id"]]
    assert sessions["archived"]["seconds"] == 99.0 and len(sessions) == 2
    assert "stopped" in mine and "finished" not in mine and mine["cells_finished"] == 1


def test_merges_beside_a_running_heartbeat_lose_no_session(tmp_path):
    path, archived = tmp_path / "timing.json", tmp_path / "archived.json"
    with SessionTiming(path, 1, dict, heartbeat_s=0.001) as timing:
        for i in range(40):  # an import merging archives while the heartbeat rewrites the file
            archived.write_text(json.dumps({"sessions": [{"id": f"a{i}", "seconds": float(i)}]}))
            timing.merge(archived)
    ids = [s["id"] for s in _sessions(path)]
    assert sorted(ids) == sorted([f"a{i}" for i in range(40)] + [timing.session["id"]])
    assert not list(tmp_path.glob("*.tmp"))


def test_a_session_records_the_machine_it_ran_on_and_the_report_names_it(tmp_path):
    import torch

    from robomutual.experiments.report import _sessions_table
    from robomutual.runtime import available_cores

    path = tmp_path / "timing.json"
    with SessionTiming(path, 1, dict, heartbeat_s=60):
        pass
    machine = _sessions(path)[-1]["machine"]
    assert machine["cores"] == available_cores() and machine["torch"] == torch.__version__
    assert machine["cpu"] and isinstance(machine["gpus"], list) and isinstance(machine["native_bf16"], bool)
    # an archive's sessions from a version that did not record the machine stay readable
    rows = _sessions_table([*_sessions(path), {"started": "2026-12-01 10:00:00", "cells": 4, "cells_finished": 4,
                                               "seconds": 600.0}])
    assert rows[-2].startswith("| 2026-12-01 10:00:00 | 4 of 4 | 10.0 | not recorded |")
    assert machine["cpu"] in rows[-1] and f"{machine['cores']} cores" in rows[-1]


def test_the_report_counts_each_policy_once_whatever_path_its_cells_recorded():
    """An imported cell records its source folder's checkpoint path, a cell evaluated here this folder's: the two are
    one policy (one training group), so its training is counted once."""
    from robomutual.experiments.report import training_seconds

    cell = {"suite": "ambiguous", "method": "robomutual", "train": "visual", "seed": 0, "train_seconds": 300.0}
    results = [{**cell, "eval": "visual", "checkpoint": "outputs/experiment/partial_labels/cells/a/train/checkpoints/last"},
               {**cell, "eval": "text:bank", "checkpoint": "outputs/experiment/main_comparison/cells/a/train/checkpoints/last"},
               {**cell, "seed": 1, "eval": "visual", "checkpoint": "x", "train_seconds": 200.0}]
    trainings = training_seconds(results)
    assert len(trainings) == 2 and sum(trainings.values()) == 500.0
