"""`robomutual quickstart --tiny` end to end."""

from __future__ import annotations

import json

from robomutual.cli import main
from robomutual.envs.episode_file import is_complete


def test_quickstart_tiny_end_to_end(tmp_path):
    run_dir = tmp_path / "run"
    assert main(["quickstart", "--tiny=true", f"--data_root={tmp_path / 'data'}", f"--output_dir={run_dir}",
                 "--workers=1", "--threads=1"]) == 0
    report = json.loads((run_dir / "report.json").read_text())
    assert report["demos"]["demos"] == 4 and report["corpus"]["demos"] == 4
    assert is_complete(tmp_path / "data" / "ambiguous_32px" / "drawer-open_demo.hdf5", 2)
    assert is_complete(tmp_path / "data" / "corpus_mt50_32px" / "reach_demo.hdf5", 2)
    assert set(report["gap"]) == {"none", "centralize", "delete", "both"}
    markdown = (run_dir / "report.md").read_text()
    assert "| centralize |" in markdown
    for name in ("heatmap_raw.png", "heatmap_collapsed.png", "tsne.png", "mean_difference.png"):
        assert (run_dir / "gap" / name).stat().st_size > 2000
        assert f"(gap/{name})" in markdown
    assert (run_dir / "pretrain" / "encoder" / "model.safetensors").is_file()
