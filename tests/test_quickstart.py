"""`robomutual quickstart --tiny` end to end."""

from __future__ import annotations

import json

import pytest

from robomutual.cli import main
from robomutual.envs.episode_file import is_complete


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("quickstart")
    run_dir = tmp_path / "run"
    # a bare --tiny, as a user types it
    assert main(["quickstart", "--tiny", f"--data_root={tmp_path / 'data'}", f"--output_dir={run_dir}",
                 "--workers=1", "--threads=1"]) == 0
    return tmp_path, run_dir


def test_quickstart_tiny_end_to_end(tiny_run):
    tmp_path, run_dir = tiny_run
    report = json.loads((run_dir / "report.json").read_text())
    assert report["demos"]["demos"] == 4 and report["corpus"]["demos"] == 4 and report["prompt_demos"]["demos"] == 2
    assert is_complete(tmp_path / "data" / "ambiguous_32px" / "drawer-open_demo.hdf5", 2)
    assert set(report["retrieval"]) == {"none", "centralize", "delete", "both"}
    checks = report["encoder_checks"]
    assert checks["num_prompt_demos"] == 2 and 0 <= checks["collapsed/visual_to_text_top1"] <= 1
    assert 0 <= checks["raw/visual_to_visual_family_top1"] <= 1
    assert set(checks["collapsed/visual_to_visual_family_top1_per_task"]) == {"drawer-open", "drawer-close"}
    assert set(report["eval"]) == {"visual", "text", "paraphrase", "text, projected", "paraphrase, projected",
                                   "wrong (visual)", "blind"}
    for label, result in report["eval"].items():
        assert result["success_any"]["n"] == 2, label
    gain = report["prompt_gain"]["visual_minus_blind"]  # estimate, low, high: the paired episodes' difference
    visual, blind = (report["eval"][c]["success_any"]["pc_success"] for c in ("visual", "blind"))
    assert gain[0] == pytest.approx(visual - blind) and gain[1] <= gain[0] <= gain[2]
    assert set(report["prompt_gain"]) == {"visual_minus_blind", "kept_text", "kept_paraphrase", "kept_text, projected",
                                          "kept_paraphrase, projected"}
    markdown = (run_dir / "report.md").read_text()
    assert "What the prompt buys" in markdown and "Lowest task with visual prompts" in markdown
    assert "| visual |" in markdown and "| blind |" in markdown and "| centralize |" in markdown
    assert "95% interval" in markdown and "Encoder checks" in markdown and "within the family, per task" in markdown
    for name in ("success.png", "gap/heatmap_raw.png", "gap/heatmap_collapsed.png",
                 "gap/tsne.png", "gap/mean_difference.png"):
        assert (run_dir / name).stat().st_size > 2000, name
    assert "(success.png)" in markdown and "(gap/tsne.png)" in markdown
    assert (run_dir / "train" / "checkpoints" / "last" / "model.safetensors").is_file()


def test_no_evaluation_text_reaches_the_corpus_statistics_or_policy(tiny_run):
    """The held-out paraphrases are evaluation prompts only: not in the corpus, not in the texts the gap
    statistics are fitted on, not in the policy's embedding file, and the policy's statistics are the corpus's."""
    import h5py
    import torch

    from robomutual.data.embeddings import EmbeddingSet
    from robomutual.embed import embed_dataset
    from robomutual.encoders import MultimodalEncoder
    from robomutual.envs.tasks import suite_tasks
    from robomutual.gap import GapStats
    from robomutual.policy.checkpoint import load_policy

    tmp_path, run_dir = tiny_run
    held_out = {p for suite in ("ambiguous", "mt50") for s in suite_tasks(suite) for p in s.eval_paraphrases}
    assert len(held_out) == 2 * 48  # two per MT50 task (the ambiguous ones are among them)
    corpus = tmp_path / "data" / "corpus_mt50_policycam_32px"
    corpus_texts = set()
    for path in corpus.glob("*.hdf5"):
        with h5py.File(path, "r") as f:
            corpus_texts |= {f["data"][d].attrs["language_instruction"] for d in f["data"]}
    assert corpus_texts and not corpus_texts & held_out
    encoder = MultimodalEncoder.load(run_dir / "pretrain" / "encoder")
    corpus_emb = embed_dataset(encoder, corpus)
    assert not set(corpus_emb.instructions) & held_out
    stats = GapStats.load(run_dir / "gap_stats_corpus.safetensors")
    refit = GapStats.fit(corpus_emb.visual, corpus_emb.text)
    torch.testing.assert_close(stats.text_mean, refit.text_mean)
    torch.testing.assert_close(stats.visual_mean, refit.visual_mean)
    policy_emb = EmbeddingSet.load(run_dir / "embeddings.safetensors")
    assert not set(policy_emb.instructions) & held_out
    model, _ = load_policy(run_dir / "train" / "checkpoints" / "last")
    torch.testing.assert_close(model.reducer.text_mean, stats.text_mean)
    torch.testing.assert_close(model.reducer.visual_mean, stats.visual_mean)


def test_policy_flags_keep_the_quickstart_profile_head_and_noise_draws():
    """draccus rebuilds the policy config from the --policy.* flags alone; the quickstart's profile, head and the
    head's noise draws must survive an unrelated policy flag, an explicit value must win, and another head brings
    its own defaults."""
    from draccus.argparsing import ArgumentParser

    from robomutual.quickstart import HEAD_DEFAULTS, POLICY_HEAD, POLICY_PROFILE, QuickstartConfig

    def parse(*flags: str) -> QuickstartConfig:
        return ArgumentParser(QuickstartConfig).parse_args(list(flags))

    draws = HEAD_DEFAULTS[POLICY_HEAD["head"]]["noise_samples"]
    default = parse().policy
    assert {k: getattr(default, k) for k in POLICY_HEAD} == POLICY_HEAD and default.noise_samples == draws
    flagged = parse("--policy.bf16=false")
    assert flagged.policy.noise_samples == draws and flagged.policy.bf16 is False
    assert flagged.policy.head == POLICY_HEAD["head"]
    # ... and its profile, and another profile when the caller names one
    assert default.profile == flagged.policy.profile == POLICY_PROFILE
    frozen = parse("--policy.profile=cpu_frozen", "--policy.bf16=false")
    assert frozen.policy.backbone == "frozen" and frozen.policy.noise_samples == draws
    # another head: its own noise draws, none of the default head's settings
    assert HEAD_DEFAULTS["ddpm"]["noise_samples"] > 1 and HEAD_DEFAULTS["regression"]["noise_samples"] == 1
    ddpm = parse("--policy.head=ddpm").policy
    assert (ddpm.head, ddpm.prediction, ddpm.noise_samples) == ("ddpm", "epsilon", HEAD_DEFAULTS["ddpm"]["noise_samples"])
    assert parse("--policy.head=ddpm", "--policy.noise_samples=2").policy.noise_samples == 2
    regression = parse("--policy.head=regression").policy
    assert (regression.head, regression.noise_samples, regression.mlp_width, regression.regression_loss) == (
        "regression", 1, 512, "l1")


def test_the_quickstarts_training_config_keeps_which_policy_fields_were_set():
    """policy_train_config changes only the modality and the gap: a dataclasses.replace would mark every policy field
    as set by the caller, and training then refuses, e.g., a frozen tower's image size it adopts otherwise."""
    from pathlib import Path

    from robomutual.presets import explicit_fields
    from robomutual.quickstart import HEAD_DEFAULTS, POLICY_HEAD, QuickstartConfig, policy_train_config

    cfg = QuickstartConfig()
    made = policy_train_config(cfg, *(Path(n) for n in "abcde"), 1, modality="text").policy
    assert explicit_fields(made) == explicit_fields(cfg.policy) == {"profile", *POLICY_HEAD,
                                                                     *HEAD_DEFAULTS[POLICY_HEAD["head"]]}
    assert made.train_modality == "text" and cfg.policy.train_modality == "visual" and made.gap == cfg.gap
    assert {**vars(made), "train_modality": "visual"} == vars(cfg.policy)
