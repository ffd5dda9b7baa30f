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
    assert report["demos"]["demos"] == 4 and report["corpus"]["demos"] == 4 and report["prompt_demos"]["demos"] == 2
    assert is_complete(tmp_path / "data" / "ambiguous_32px" / "drawer-open_demo.hdf5", 2)
    assert set(report["retrieval"]) == {"none", "centralize", "delete", "both"}
    assert set(report["eval"]) == {"visual", "text", "paraphrase", "wrong (visual)", "blind"}
    for label, result in report["eval"].items():
        assert result["success_any"]["n"] == 2, label
    markdown = (run_dir / "report.md").read_text()
    assert "| visual |" in markdown and "| blind |" in markdown and "| centralize |" in markdown
    for name in ("success.png", "success_last_step.png", "gap/heatmap_raw.png", "gap/heatmap_collapsed.png",
                 "gap/tsne.png", "gap/mean_difference.png"):
        assert (run_dir / name).stat().st_size > 2000, name
    assert "(success.png)" in markdown and "(gap/tsne.png)" in markdown
    assert (run_dir / "train" / "checkpoints" / "last" / "model.safetensors").is_file()
