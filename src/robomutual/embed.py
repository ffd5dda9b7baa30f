"""``robomutual embed``: the embedding cache of a dataset, computed once.

For every demo: the visual goal ``phi_V(last agent-view frame) - phi_V(first)``. For every task: its
instruction and, for built-in tasks, its paraphrases. One safetensors file (``EmbeddingSet``) with the
encoder's identity; policy training and the gap tools read it instead of running the encoder every step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from robomutual.data.embeddings import EmbeddingSet, demo_fingerprint
from robomutual.data.episodes import FrameReader, demo_for, index_episodes
from robomutual.data.keys import DEFAULT_KEYS, DataKeys
from robomutual.encoders.multimodal import EncoderConfig, MultimodalEncoder
from robomutual.envs.tasks import training_paraphrases
from robomutual.errors import InputError
from robomutual.runs import RunConfig, make_run_dir
from robomutual.runtime import configure_threads, resolve_device


@dataclass
class EmbedConfig(RunConfig):
    # Short name for the run; part of the output folder's name.
    name: str = "embed"
    # Folder (or files) of episode HDF5 files, or a LeRobotDataset v3 folder.
    dataset: str | None = None
    # Which cameras / state / action / instruction of --dataset to read (robomutual.data.keys; unset: the defaults).
    keys: DataKeys = field(default_factory=DataKeys)
    # Saved encoder folder (from `robomutual pretrain`); without it, a fresh encoder from `encoder` (untrained).
    encoder_dir: str | None = None
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    # Add the built-in TRAINING paraphrases of known tasks to the texts (never the held-out evaluation ones).
    paraphrases: bool = True
    # Frames per forward pass of the visual tower.
    batch_size: int = 64
    # Output file; default <run folder>/embeddings.safetensors.
    out: str | None = None
    # auto (CUDA when torch sees a GPU, else the CPU) | cpu | cuda | cuda:<index>: where the encoder runs (the
    # embeddings are saved from the CPU either way). Untested on a GPU so far.
    device: str = "auto"
    # Also save the encoder here (for one built from `encoder` flags, e.g. a DecisionNCE checkpoint), so that
    # `robomutual train --encoder_dir=<it>` can record its identity.
    save_encoder: str | None = None


def load_or_build_encoder(encoder_dir: str | None, config: EncoderConfig) -> MultimodalEncoder:
    return MultimodalEncoder.load(encoder_dir) if encoder_dir else MultimodalEncoder(config)


@torch.no_grad()
def embed_dataset(encoder: MultimodalEncoder, dataset: str | Path, paraphrases: bool = True,
                  batch_size: int = 64, keys: DataKeys = DEFAULT_KEYS) -> EmbeddingSet:
    encoder.eval()
    refs = index_episodes(dataset, keys)
    task_names = sorted({r.task for r in refs})
    task_index = {t: i for i, t in enumerate(task_names)}
    reader = FrameReader()
    goals, fingerprints = [], []
    for start in range(0, len(refs), batch_size):
        chunk = refs[start:start + batch_size]
        firsts = np.stack([reader.read(r, [0])[0] for r in chunk])
        lasts = np.stack([reader.read(r, [r.length - 1])[0] for r in chunk])
        # the frames just read identify the demo (with its actions), so that training can tell a different
        # dataset under the same file names
        for ref, first, last in zip(chunk, firsts, lasts, strict=True):
            fingerprints.append(demo_fingerprint(first, last, demo_for(ref).actions()))
        goals.append(encoder.encode_visual_goal(torch.from_numpy(firsts), torch.from_numpy(lasts)))
    reader.close()
    texts, text_task, canonical = [], [], []
    for task in task_names:
        own = next(r.file_instruction for r in refs if r.task == task)
        # training paraphrases only: the held-out ones are evaluation prompts and must not reach the cache,
        # the gap statistics fitted on it, or a policy trained on it
        options = [own] + ([p for p in training_paraphrases(task) if p != own] if paraphrases else [])
        texts += options
        text_task += [task_index[task]] * len(options)
        canonical += [True] + [False] * (len(options) - 1)
    text_emb = torch.cat([encoder.encode_text(texts[i:i + 256]) for i in range(0, len(texts), 256)])
    return EmbeddingSet(
        visual=torch.cat(goals).float().cpu(), visual_task=torch.tensor([task_index[r.task] for r in refs]),
        text=text_emb.float().cpu(), text_task=torch.tensor(text_task), task_names=task_names, instructions=texts,
        encoder=encoder.identity, visual_episode=[r.name for r in refs],
        text_is_canonical=canonical, visual_fingerprint=fingerprints)


def embed(cfg: EmbedConfig) -> Path:
    if not cfg.dataset:
        raise InputError("--dataset is required: a folder of episode HDF5 files (from `robomutual demos`)")
    configure_threads(cfg.threads)
    encoder = load_or_build_encoder(cfg.encoder_dir, cfg.encoder)
    if cfg.save_encoder:
        encoder.save(cfg.save_encoder)
    encoder.to(resolve_device(cfg.device))
    embeddings = embed_dataset(encoder, cfg.dataset, cfg.paraphrases, cfg.batch_size, cfg.keys)
    run_dir = make_run_dir("embed", cfg)
    out = Path(cfg.out) if cfg.out else run_dir / "embeddings.safetensors"
    embeddings.save(out)
    print(f"{embeddings.visual.shape[0]} visual goals, {embeddings.text.shape[0]} texts of "
          f"{len(embeddings.task_names)} tasks -> {out}")
    return out
