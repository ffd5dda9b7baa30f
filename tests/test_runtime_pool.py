"""Worker pools end without multiprocessing's "leaked semaphore objects" warning (eval and demo generation)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import robomutual

# A spawn pool whose workers each hold a semaphore, as torch and the server client make in eval's workers; the
# resource tracker warns of it at exit unless the workers exited on their own (their finalizers unlink it).
SCRIPT = textwrap.dedent("""
    import multiprocessing as mp
    import sys
    import time

    from robomutual.pools import finish_pool

    _held = []

    def init():
        _held.append(mp.get_context("spawn").Semaphore(1))

    def square(x):
        return x * x

    if __name__ == "__main__":
        with mp.get_context("spawn").Pool(2, initializer=init) as pool:
            assert sorted(pool.imap_unordered(square, range(4))) == [0, 1, 4, 9]
            if sys.argv[1] == "finish":
                finish_pool(pool, grace_s=30.0)
            else:  # workers still busy when the `with` terminates them (idle ones may win the race and exit cleanly)
                for _ in range(2):
                    pool.apply_async(time.sleep, (60,))
                time.sleep(1.0)
""")


def _stderr(tmp_path, mode: str) -> str:
    script = tmp_path / "pool.py"
    script.write_text(SCRIPT)
    # the package this test imported (a worktree's, where one runs the tests), not whichever one is installed
    env = {**os.environ, "PYTHONPATH": str(Path(robomutual.__file__).parents[1])}
    done = subprocess.run([sys.executable, str(script), mode], capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 0, done.stderr
    return done.stderr


def test_finished_pool_leaves_no_semaphores(tmp_path):
    assert "leaked semaphore" not in _stderr(tmp_path, "finish")


def test_terminated_workers_warn_so_the_check_above_can_fail(tmp_path):
    # the control: workers terminated before they exit leave their semaphores, and the tracker warns
    assert "leaked semaphore" in _stderr(tmp_path, "terminate")
