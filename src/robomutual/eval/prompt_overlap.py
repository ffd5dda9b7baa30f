"""Whether an evaluation's prompt demos are the policy's own training demos.

Visual prompts must come from held-out demos: a training demo's goal is one the policy was fit on, and with
``paired`` projection (``robomutual.policy.goal_bank``) a training demo's frames find themselves in the bank, an
exact lookup of their instruction. Demos are matched by ``demo_fingerprint`` (length, first and last frame, actions),
against the fingerprints of the embedding file the checkpoint was trained from.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from robomutual.data.embeddings import EmbeddingSet, fingerprint_of
from robomutual.data.episodes import demo_for, index_episodes
from robomutual.data.keys import DataKeys
from robomutual.errors import InputError


def prompt_fingerprints(prompt_dataset: str | Path, keys: DataKeys) -> dict[str, str]:
    """demo name (file:demo) -> fingerprint of every demo of ``prompt_dataset`` (two frames and the actions each)."""
    return {ref.name: fingerprint_of(demo_for(ref)) for ref in index_episodes(prompt_dataset, keys)}


def training_fingerprints(checkpoint: str | Path) -> set[str] | None:
    """The fingerprints of the demos a checkpoint trained on (its recorded embedding file's), None where that file
    is not here or records none."""
    meta = json.loads((Path(checkpoint) / "config.json").read_text())
    path = meta.get("embeddings")
    if not path or not Path(path).is_file():
        return None
    fingerprints = EmbeddingSet.load(path).visual_fingerprint
    return set(fingerprints) if fingerprints else None


def check_prompts_held_out(checkpoint: str | Path, prompts: dict[str, str], refuse: bool, why: str) -> None:
    """Refuse (``refuse``) or warn loudly when prompt demos (name -> fingerprint) are training demos of the policy
    in ``checkpoint``; say so when the check cannot be made."""
    trained = training_fingerprints(checkpoint)
    if trained is None:
        print(f"[eval] WARNING: could not check that the prompt demos are held out: {checkpoint}/config.json names "
              "no readable embedding file with demo fingerprints (the policy's training demos)", file=sys.stderr,
              flush=True)
        return
    shared = sorted(name for name, fingerprint in prompts.items() if fingerprint in trained)
    if not shared:
        return
    message = (f"{len(shared)} of the {len(prompts)} prompt demos are demos the policy trained on (e.g. "
               f"{', '.join(shared[:3])}): visual prompts must come from held-out demos ({why}); pass a "
               "--prompt_dataset of demos recorded apart from the training data")
    if refuse:
        raise InputError(message)
    print(f"[eval] WARNING: {message}", file=sys.stderr, flush=True)
