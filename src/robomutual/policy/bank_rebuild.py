"""``robomutual goal-bank``: the goal bank of a checkpoint saved before banks were kept, rebuilt from the dataset and
embedding file its config.json records. Above both the checkpoint (whose recorded keys it reads) and the bank."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from robomutual.data.embeddings import EmbeddingSet, fingerprint_of
from robomutual.data.episodes import demo_for, index_episodes
from robomutual.encoders.identity import EncoderIdentity
from robomutual.errors import IncompatibleError, InputError
from robomutual.policy.checkpoint import meta_keys
from robomutual.policy.data import check_fingerprint, demo_embedding_rows
from robomutual.policy.goal_bank import GoalBank


def rebuild_goal_bank(checkpoint: str | Path) -> Path:
    """Write the goal bank of a checkpoint saved before banks were kept, from the dataset and embedding file its
    config.json records (read with its recorded dataset keys; relative paths from the current folder, as training
    read them): the same rows training read. The embedding file must come from the checkpoint's encoder and every
    demo must be the one it embedded (fingerprints), so that a dataset regenerated or extended since training
    cannot put demos the policy never trained on into its bank."""
    checkpoint = Path(checkpoint)
    meta = json.loads((checkpoint / "config.json").read_text())
    dataset, embeddings_path = meta.get("dataset"), meta.get("embeddings")
    if not dataset or not embeddings_path:
        raise IncompatibleError(f"{checkpoint}/config.json records no training dataset and embedding file")
    embeddings = EmbeddingSet.load(embeddings_path)
    recorded = EncoderIdentity.from_dict(meta["encoder"])
    if embeddings.encoder != recorded:
        raise IncompatibleError(f"{embeddings_path} was embedded by encoder {embeddings.encoder.to_dict()}, but the "
                                f"policy in {checkpoint} was trained on {recorded.to_dict()}")
    keys = meta_keys(checkpoint)
    refs = index_episodes(dataset, keys)
    rows = demo_embedding_rows(refs, embeddings, dataset)
    for ref, (goal_row, _) in zip(refs, rows, strict=True):
        # the fingerprint reads the first and last frames only: the others are not decoded
        check_fingerprint(fingerprint_of(demo_for(ref)), embeddings, goal_row, ref.name, dataset, keys)
    return GoalBank.from_rows(embeddings, rows).save(checkpoint)


@dataclass
class GoalBankConfig:
    # Policy checkpoint folder saved without a goal_bank.safetensors (trained before banks were kept).
    policy: str | None = None


def goal_bank_command(cfg: GoalBankConfig) -> Path:
    """The `goal-bank` verb: ``rebuild_goal_bank`` for ``--policy``."""
    if not cfg.policy:
        raise InputError("--policy is required: a checkpoint folder of `robomutual train`")
    path = rebuild_goal_bank(cfg.policy)
    print(f"goal bank -> {path}")
    return path
