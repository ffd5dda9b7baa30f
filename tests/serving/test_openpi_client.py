"""openpi's own client (openpi-client 0.1.2, numpy < 2, its own virtual environment) against `robomutual serve`.

The virtual environment is built once and kept in pytest's cache folder (``.pytest_cache/d/openpi_client_venv``),
so only a fresh checkout (or CI) pays the install. The test is skipped, saying why, only if that environment
cannot be made (no network to PyPI, no venv module, an install that times out).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("websockets", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")
pytest.importorskip("msgpack", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")

from robomutual.serving import PolicyClient
from tests.serving.conftest import observation, policy_server

OPENPI_REQUIREMENTS = ["openpi-client==0.1.2", "numpy<2", "typing_extensions"]  # it imports typing_extensions undeclared

SCRIPT = r"""
import json, sys
import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy

url, token, folder = sys.argv[1], sys.argv[2], sys.argv[3]
obs = {k: np.load(f"{folder}/{k.replace('/', '_')}.npy") for k in
       ("observation/image", "observation/wrist_image", "observation/state")}
policy = WebsocketClientPolicy(host=url, api_key=token)
meta = policy.get_server_metadata()
# a sensor of this robot that the policy does not read (issue 42: openpi's server ignores such keys, and so does ours)
reply = policy.infer({**obs, "prompt": "move the square to the left", "observation/joint_velocity": np.zeros(7)})
np.save(f"{folder}/actions.npy", reply["actions"])
try:
    policy.infer({**obs, "observation/image": obs["observation/image"][..., 0], "prompt": "go"})
    error = None
except RuntimeError as exc:
    error = str(exc)
again = policy.infer({**obs, "prompt": "move the square to the left"})
print(json.dumps({"numpy": np.__version__, "meta": meta, "error": error, "again": again["actions"].shape,
                  "timing": sorted(reply["server_timing"])}))
"""


@pytest.fixture(scope="session")
def openpi_python(request) -> Path:
    folder = Path(request.config.cache.mkdir("openpi_client_venv"))
    python = folder / "bin" / "python"
    marker = folder / "installed.json"
    if marker.is_file() and python.is_file() and json.loads(marker.read_text()) == OPENPI_REQUIREMENTS:
        return python
    steps = [[sys.executable, "-m", "venv", "--clear", str(folder)],
             [str(python), "-m", "pip", "install", "--quiet", *OPENPI_REQUIREMENTS]]
    for step in steps:
        try:
            done = subprocess.run(step, capture_output=True, text=True, timeout=600)
        except subprocess.TimeoutExpired as exc:
            pytest.skip(f"cannot make openpi-client's virtual environment: {' '.join(step[:4])} ... took more than "
                        f"{exc.timeout:.0f} s (no or slow network to PyPI?)")
        if done.returncode != 0:
            pytest.skip(f"cannot make openpi-client's virtual environment ({' '.join(step[:4])} ...: "
                        f"{(done.stderr or done.stdout).strip()[-500:]})")
    marker.write_text(json.dumps(OPENPI_REQUIREMENTS))
    return python


def test_openpi_websocket_client_gets_metadata_and_actions(openpi_python, tiny_checkpoint, tmp_path):
    obs = observation(3)
    arrays = {"observation_image": obs["agentview"], "observation_wrist_image": obs["wrist"],
              "observation_state": obs["state"]}
    for name, value in arrays.items():
        np.save(tmp_path / f"{name}.npy", value)
    server = policy_server(tiny_checkpoint, tmp_path / "serve", "--token=tok3n").wait_ready()
    try:
        done = subprocess.run([str(openpi_python), "-c", SCRIPT, server.url, "tok3n", str(tmp_path)],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        out = json.loads(done.stdout.strip().splitlines()[-1])
        assert out["numpy"].startswith("1.")  # really the numpy < 2 side
        assert out["meta"]["protocol_version"] == 1 and out["meta"]["action"]["chunk"] == 4
        assert out["timing"] == ["batch_size", "infer_ms", "queue_ms"] and out["again"] == [4, 4]
        assert out["error"].startswith("Error in inference server:\nbad request: 'observation/image'")
        # a fresh connection starts an episode at the server's default seed: openpi's client and ours agree (the
        # extra key openpi's client sent changed nothing)
        with PolicyClient(server.url, token="tok3n") as ours:
            expected = ours.infer(obs, "move the square to the left")["actions"]
        assert np.array_equal(np.load(tmp_path / "actions.npy"), expected)
    finally:
        server.stop()


def test_the_openpi_example_replays_an_episode_through_the_server(openpi_python, tiny_checkpoint, tmp_path):
    """examples/openpi_robot_client.py in openpi-client's own environment: a recorded episode of 6 frames, chunks of 4,
    so two requests (the first with reset) and 6 actions executed."""
    frames = [observation(seed) for seed in range(6)]
    np.savez(tmp_path / "episode.npz", agentview=np.stack([f["agentview"] for f in frames]),
             wrist=np.stack([f["wrist"] for f in frames]), state=np.stack([f["state"] for f in frames]))
    server = policy_server(tiny_checkpoint, tmp_path / "serve", "--token=tok3n").wait_ready()
    try:
        done = subprocess.run([str(openpi_python), str(Path(__file__).resolve().parents[2] / "examples" / "openpi_robot_client.py"),
                               f"--host={server.url}", "--token=tok3n", f"--replay={tmp_path / 'episode.npz'}",
                               "--prompt=move the square to the left"], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        assert "episode 0: 6 steps" in done.stdout and "'chunk': 4" in done.stdout
        assert sum(line.startswith("step ") for line in done.stdout.splitlines()) == 6
    finally:
        server.stop()
