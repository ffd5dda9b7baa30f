"""What loads without the `serve` extra or without torch, and the flags that refuse a setup that cannot work."""

from __future__ import annotations

import subprocess
import sys

import pytest

from robomutual.errors import InputError
from tests.serving.conftest import REPO, server_env, stub_server

WITHOUT_EXTRA = "import sys\nsys.modules['websockets'] = None\nsys.modules['msgpack'] = None\n"


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO,
                          env=server_env())


def test_every_verb_loads_without_the_serve_extra():
    done = _python(WITHOUT_EXTRA + "from robomutual.cli import main\nassert main(['--help']) == 0\n"
                   "main(['train', '--help'])\n")
    assert done.returncode == 0, done.stderr
    assert "serve" in done.stdout and "--steps" in done.stdout  # the verb list, then train's flags
    done = _python(WITHOUT_EXTRA + "from robomutual.cli import main\nsys.exit(main(['serve', '--policy=x']))\n")
    assert done.returncode == 1 and "needs the serve extra" in done.stderr and "robomutual[serve]" in done.stderr
    done = _python(WITHOUT_EXTRA + "from robomutual.serving import PolicyClient\n")
    assert done.returncode != 0 and "PolicyClient needs the serve extra" in done.stderr


def test_a_stub_server_loads_no_torch():
    done = _python("import sys\nimport robomutual.serving.stubs, robomutual.serving.server, robomutual.serving.client\n"
                   "from robomutual.serving import PolicyClient, GoalImage\n"
                   "assert 'torch' not in sys.modules, 'torch was imported'\n")
    assert done.returncode == 0, done.stderr


def test_environment_and_demo_workers_load_no_torch():
    # batched eval's environment processes and demo generation's workers import these alone: torch would cost
    # each spawned worker seconds of CPU (and a replacement worker, every few demos, again)
    done = _python("import sys\nimport robomutual.eval.env_process, robomutual.envs.demos\n"
                   "assert 'torch' not in sys.modules, 'torch was imported'\n")
    assert done.returncode == 0, done.stderr


def test_eval_through_a_batching_server_with_several_workers_is_refused(tmp_path):
    pytest.importorskip("websockets", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")
    from robomutual.eval.run import EvalConfig, _server_metadata, evaluate

    batching = stub_server("--max_batch=16").wait_ready()
    try:
        cfg = EvalConfig(server=batching.url, workers=2, tasks=["drawer-open"], prompt="text",
                         output_dir=tmp_path / "out")
        with pytest.raises(InputError, match=r"--workers=2 .*--max_batch=16.*use --workers=1 or start the server "
                                             r"with --max_batch=1"):
            evaluate(cfg)
        assert not (tmp_path / "out").exists()  # refused before any work
        assert _server_metadata(EvalConfig(server=batching.url, workers=1))["server"]["max_batch"] == 16
    finally:
        batching.stop()
    alone = stub_server("--max_batch=1").wait_ready()
    try:
        assert _server_metadata(EvalConfig(server=alone.url, workers=2))["server"]["max_batch"] == 1
    finally:
        alone.stop()
