"""`robomutual eval --server=...`: rollouts through a server equal in-process rollouts, seed for seed."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("websockets", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")
pytest.importorskip("msgpack", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")

from robomutual.cli import main
from robomutual.errors import InputError
from robomutual.eval.run import EvalConfig, evaluate
from tests.serving.conftest import policy_server

pytest.importorskip("metaworld", reason="the sim extra is not installed")


def _eval(out, *flags, workers=1):
    assert main(["eval", "--tasks=[drawer-open,drawer-close]", "--prompt=text", "--episodes=2", "--max_steps=6",
                 "--image_size=32", f"--workers={workers}", "--videos_per_task=2", "--video_format=gif",
                 f"--output_dir={out}", *flags]) == 0
    info = json.loads((out / "eval_info.json").read_text())
    videos = {p.name: p.read_bytes() for p in sorted((out / "videos").iterdir())}
    return info, videos


def test_eval_through_a_server_equals_eval_in_process(tiny_checkpoint, tmp_path):
    local, local_videos = _eval(tmp_path / "local", f"--policy={tiny_checkpoint}")
    server = policy_server(tiny_checkpoint, tmp_path / "serve").wait_ready()
    try:
        remote, remote_videos = _eval(tmp_path / "remote", f"--server={server.url}")
    finally:
        server.stop()
    assert len(local["per_episode"]) == 4
    assert remote["per_episode"] == local["per_episode"]
    assert remote["aggregated"] == local["aggregated"]
    # every frame of every episode is the same, so every action was (the videos are the rollouts' frames)
    assert len(local_videos) == 4 and remote_videos == local_videos
    meta = json.loads((tmp_path / "remote" / "server_metadata.json").read_text())
    assert meta["policy"]["checkpoint"] == "/".join(tiny_checkpoint.resolve().parts[-3:])  # no absolute path
    assert str(tiny_checkpoint.parent.parent.parent) not in json.dumps(meta)
    # the frames do follow the actions: another chunk execution gives other videos
    _, receding_videos = _eval(tmp_path / "receding", f"--policy={tiny_checkpoint}", "--execution=receding")
    assert receding_videos != local_videos


def test_eval_with_two_workers_through_a_server_that_runs_requests_alone_equals_eval_in_process(tiny_checkpoint,
                                                                                                  tmp_path):
    local, local_videos = _eval(tmp_path / "local", f"--policy={tiny_checkpoint}")
    server = policy_server(tiny_checkpoint, tmp_path / "serve", "--max_batch=1").wait_ready()
    try:
        remote, remote_videos = _eval(tmp_path / "remote", f"--server={server.url}", workers=2)
    finally:
        server.stop()
    assert remote["per_episode"] == local["per_episode"] and remote_videos == local_videos


def test_eval_server_flags_are_checked():
    with pytest.raises(InputError, match="pass one of --policy"):
        evaluate(EvalConfig(tasks=["drawer-open"], prompt="text"))
    with pytest.raises(InputError, match="pass one of --policy"):
        evaluate(EvalConfig(policy="p", server="ws://127.0.0.1:1", tasks=["drawer-open"], prompt="text"))
    with pytest.raises(InputError, match="control='blind' needs the policy in process"):
        EvalConfig(server="ws://127.0.0.1:1", control="blind")
    with pytest.raises(InputError, match="must be a ws:// or wss://"):
        EvalConfig(server="http://127.0.0.1:1")
