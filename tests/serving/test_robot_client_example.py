"""examples/robot_client.py drives a Meta-World task through a real `robomutual serve` process."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.serving.conftest import policy_server, server_env

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def test_robot_client_example_runs_episodes_against_a_server(tiny_checkpoint, tmp_path):
    pytest.importorskip("metaworld", reason="the `sim` extra is not installed")
    pytest.importorskip("websockets", reason="the `serve` extra is not installed")
    server = policy_server(tiny_checkpoint, tmp_path / "serve").wait_ready()
    try:
        done = subprocess.run([sys.executable, str(EXAMPLES / "robot_client.py"), f"--server={server.url}",
                               "--task=drawer-open", "--prompt=open the drawer", "--episodes=2", "--max_steps=8"],
                              capture_output=True, text=True, timeout=300, env=server_env())
        assert done.returncode == 0, done.stdout + done.stderr
        assert re.search(r"success \d / 2", done.stdout), done.stdout
        assert "'state'" in done.stdout  # it printed the observation spec the server expects
    finally:
        server.stop()
