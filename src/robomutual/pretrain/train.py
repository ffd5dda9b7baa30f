"""``robomutual pretrain``: DecisionNCE on episode files; only the visual tower trains.

    robomutual pretrain --datasets='[data/corpus_mt50_policycam_96px]' --steps=1500 --batch_size=64
    robomutual pretrain --recipe=decisionnce ...   # DecisionNCE's own settings (for a CLIP initialisation)
    torchrun --nproc_per_node=2 -m robomutual.cli pretrain ...     # DDP: gloo on CPU, NCCL on GPUs

Per step: every rank embeds its share of frame pairs, the pairs and instruction embeddings of all ranks are
gathered (with gradients), and each rank computes the loss over the global batch, so B per rank x world
processes behaves like one batch of B x world. Instruction embeddings come from the frozen text tower once,
at start-up, for every distinct instruction of the data.

``--recipe`` names a preset of six loss and augmentation fields; a flag given explicitly wins over it. ``scratch``
(the default, and the fields' defaults) is what works from a random initialisation on this project's data (the
quickstart's encoder: docs/results.md, "Encoder recipe"); ``decisionnce`` is DecisionNCE's released settings, which
stayed at chance from random init here and suit a CLIP initialisation.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from robomutual.checkpointing import (
    load_training_state,
    resolve_checkpoint,
    rng_state,
    save_checkpoint,
    save_training_state,
)
from robomutual.data.episodes import index_episodes
from robomutual.data.keys import DataKeys
from robomutual.distributed import DistInfo, gather_with_grad, init_distributed, print0, shared_run_dir
from robomutual.encoders.multimodal import EncoderConfig, MultimodalEncoder
from robomutual.envs.scenes import metaworld_scenes
from robomutual.errors import InputError
from robomutual.presets import apply_preset, preset_field, records_explicit_fields
from robomutual.pretrain.losses import decisionnce_p_loss, decisionnce_t_loss
from robomutual.pretrain.pairs import FramePairDataset, StepBatchSampler
from robomutual.runs import RunConfig, make_run_dir
from robomutual.runtime import configure_threads, seed_everything, warn_if_emulated_bf16
from robomutual.training import Loggers, TrainingProgress, warmup_cosine

# The visual tower's input size when pretraining from scratch on a CPU (the quickstart's and the grids' encoder).
PRETRAIN_IMAGE_SIZE = 64


def pretrain_encoder(**given: object) -> EncoderConfig:
    """The encoder pretraining builds by default (resnet18 at PRETRAIN_IMAGE_SIZE), under the fields ``given``."""
    return EncoderConfig(**{"visual": "resnet18", "image_size": PRETRAIN_IMAGE_SIZE, **given})


# The loss and augmentation fields each --recipe sets (unless the flag is given).
PRETRAIN_RECIPES: dict[str, dict[str, object]] = {
    # from random init: same-instruction masking, a learned temperature from CLIP's 1/0.07, pairs that are always
    # the clip's (first, last) frames, mild augmentation (held-out retrieval 0.65-0.68 V->T at 400 steps, against
    # chance with DecisionNCE's settings: docs/results.md, "Encoder recipe")
    "scratch": {"mask_same_instruction": True, "learn_logit_scale": True, "logit_scale": 14.3, "endpoint_prob": 1.0,
                "crop_scale_min": 0.8, "brightness": 0.0},
    # DecisionNCE's released settings (a fixed logit scale of 100 suits its CLIP initialisation)
    "decisionnce": {"mask_same_instruction": False, "learn_logit_scale": False, "logit_scale": 100.0,
                    "endpoint_prob": 0.0, "crop_scale_min": 0.2, "brightness": 0.5},
}


@records_explicit_fields
@dataclass
class PretrainConfig(RunConfig):
    # Short name for the run; part of the output folder's name.
    name: str = "pretrain"
    # Folders (or files) of episode HDF5 files, ours or LIBERO's; mixed with `weights` (default: equal).
    datasets: list[str] = field(default_factory=lambda: ["data/corpus_mt50_policycam_96px"])
    # Mixture weights of the datasets, one per entry (default: equal).
    weights: list[float] | None = None
    # Which camera of the datasets to read (--keys.agent; robomutual.data.keys; unset: the defaults), for all of them.
    keys: DataKeys = field(default_factory=DataKeys)
    # scratch (what works from random init) | decisionnce (DecisionNCE's settings): sets the six fields marked
    # "recipe" below unless their flag is given; the defaults shown are scratch's
    recipe: str = "scratch"
    # --encoder.* flags are set on top of pretrain_encoder's 64 px, not EncoderConfig's own 96 (presets.preset_field)
    encoder: EncoderConfig = preset_field(pretrain_encoder)
    # t: DecisionNCE-T (embedding difference vs instruction) | p: DecisionNCE-P (difference of cosines)
    loss: str = "t"
    # recipe. The (initial) logit scale: DecisionNCE's fixed 100 suits a CLIP initialisation; from random init a
    # learned temperature starting at CLIP's 1/0.07 trains faster
    logit_scale: float = 14.3
    # recipe. Learn the temperature (CLIP-style, capped at 100) instead of keeping logit_scale fixed.
    learn_logit_scale: bool = True
    # recipe. Leave the other samples of the same instruction out of each row and column (they are not negatives).
    mask_same_instruction: bool = True
    # Also leave out the other samples of the same TASK (paraphrases of one task are then not negatives).
    mask_same_task: bool = False
    # recipe. Probability that a pair is the clip's (first, last) frame, the pair a visual goal is made of.
    endpoint_prob: float = 1.0
    # Share of each batch drawn as sibling pairs: a clip of one task beside a clip of another task of the same scene
    # (drawer-open beside drawer-close), the hard negative a prompt must be told apart from.
    sibling_share: float = 0.0
    # Which tasks share a scene, for sibling_share: metaworld (from the environments' model files) or a JSON file
    # {task: scene} (tasks as the episode files name them).
    sibling_scenes: str = "metaworld"
    # Contrast with the instructions' embeddings minus their mean (over the corpus's distinct instructions).
    # The frozen text tower puts opposite instructions close together (MiniLM: cos("open the drawer", "close the
    # drawer") = 0.905); their shared component is what centralize removes later, so the visual goals learn
    # the directions that tell tasks apart instead of that shared offset.
    center_text: bool = False
    # Global batch (frame pairs per step over all processes).
    batch_size: int = 64
    # Optimiser steps.
    steps: int = 1500
    # Peak learning rate (AdamW), after a linear warm-up, then cosine decay.
    lr: float = 3e-4
    # AdamW weight decay of the weight matrices (not of norms and biases).
    weight_decay: float = 1e-4
    # Linear learning-rate warm-up steps.
    warmup_steps: int = 100
    # Final learning rate as a share of lr.
    min_lr_ratio: float = 0.01
    # recipe. Smallest crop (share of the frame's area) of the random resized crop both frames of a pair share.
    crop_scale_min: float = 0.8
    # recipe. Brightness jitter per frame: a factor drawn from [1 - brightness, 1 + brightness].
    brightness: float = 0.0
    # bf16 autocast (fast only where the CPU or GPU computes bf16 natively).
    bf16: bool = False
    # channels_last memory format for the visual tower (faster convolutions on CPU with bf16)
    channels_last: bool = False
    # Read every corpus frame into memory first (about 2 GB for the built-in corpus at 96 px); then
    # num_workers=0 is fastest, since loader processes compete with the model for the CPU.
    preload: bool = False
    # DataLoader processes reading frames (0: in this process).
    num_workers: int = 1
    # Write a resumable checkpoint every this many steps.
    save_every: int = 500
    # Log loss, learning rate and throughput every this many steps.
    log_every: int = 20
    # Checkpoint folder, or a run folder whose checkpoints/last is used: continue exactly from there.
    resume: str | None = None
    # Also log to TensorBoard (the `logging` extra).
    tensorboard: bool = False
    # Also log to Weights & Biases (the `logging` extra).
    wandb: bool = False
    # Show a progress bar.
    progress: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        apply_preset(self, PRETRAIN_RECIPES, self.recipe, "recipe")
        if self.loss not in ("t", "p"):
            raise InputError(f"loss={self.loss!r} must be 't' (DecisionNCE-T) or 'p' (DecisionNCE-P)")
        if not 0 < self.logit_scale <= 100:
            raise InputError(f"logit_scale={self.logit_scale} must be in (0, 100]")
        if self.sibling_share > 0 and self.batch_size % 2:
            raise InputError(f"sibling_share={self.sibling_share} pairs samples: batch_size={self.batch_size} must be even")
        if self.steps < 1 or self.batch_size < 2:
            raise InputError(f"steps={self.steps} must be >= 1 and batch_size={self.batch_size} >= 2 (negatives)")


def lr_at(step: int, cfg: PretrainConfig) -> float:
    return warmup_cosine(step, cfg.steps, cfg.warmup_steps, cfg.min_lr_ratio)


def scene_map(spec: str) -> dict[str, str]:
    """The task -> scene map that ``sibling_scenes`` names."""
    if spec == "metaworld":
        return metaworld_scenes()
    path = Path(spec)
    if not path.is_file():
        raise InputError(f"sibling_scenes={spec!r} is neither 'metaworld' nor a JSON file of {{task: scene}}")
    try:
        scenes = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"sibling_scenes={spec}: not JSON ({exc})") from exc
    if not isinstance(scenes, dict) or not all(isinstance(v, str) for v in scenes.values()):
        raise InputError(f"sibling_scenes={spec}: must map each task name to a scene name (strings)")
    return scenes


def build_dataset(cfg: PretrainConfig) -> FramePairDataset:
    sources = [index_episodes(d, cfg.keys) for d in cfg.datasets]
    return FramePairDataset(sources, cfg.weights, cfg.encoder.image_size, (cfg.crop_scale_min, 1.0),
                            cfg.brightness, seed=cfg.seed, preload=cfg.preload, endpoint_prob=cfg.endpoint_prob,
                            sibling_share=cfg.sibling_share,
                            scene_of=scene_map(cfg.sibling_scenes) if cfg.sibling_share > 0 else None)


def contrastive_loss(model: torch.nn.Module, encoder: MultimodalEncoder, frames: torch.Tensor, text: torch.Tensor,
                     info: DistInfo, kind: str = "t", logit_scale: float | torch.Tensor = 100.0, bf16: bool = False,
                     channels_last: bool = False, text_ids: torch.Tensor | None = None,
                     task_ids: torch.Tensor | None = None) -> torch.Tensor:
    """DecisionNCE loss of this rank's frame pairs (b, 2, 3, S, S) against the pairs of every rank.

    ``text_ids`` / ``task_ids`` (b,): this rank's instruction / task ids; given, the other samples of the same
    instruction / task are masked (see losses).
    """
    b = frames.shape[0]
    x = encoder.preprocess(frames.flatten(0, 1))
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    with torch.autocast(info.device.type, dtype=torch.bfloat16, enabled=bf16):
        emb = model(x).float().view(b, 2, -1)
    first, last = gather_with_grad(emb[:, 0], info), gather_with_grad(emb[:, 1], info)
    text_all = gather_with_grad(text, info)
    ids, tasks = (None if i is None else gather_with_grad(i.float()[:, None], info)[:, 0].long()
                  for i in (text_ids, task_ids))
    if kind == "t":
        return decisionnce_t_loss(last - first, text_all, logit_scale, ids, tasks)
    return decisionnce_p_loss(first, last, text_all, logit_scale, ids, tasks)


# the settings that define a pretraining run's data and loss: a resumed run must keep them
RESUME_KEYS = ("loss", "batch_size", "center_text", "mask_same_task", "sibling_share", "sibling_scenes",
               *PRETRAIN_RECIPES["scratch"])


def check_resume_settings(cfg: PretrainConfig, saved_json: str | None) -> None:
    """Refuse to resume with other loss or data settings than the checkpoint's run (a silent change of, say, the
    frame pairs would continue another recipe from the old weights)."""
    if saved_json is None:
        return
    saved = json.loads(saved_json)
    changed = [f"{key}={saved[key]!r} there, {getattr(cfg, key)!r} here" for key in RESUME_KEYS
               if key in saved and saved[key] != getattr(cfg, key)]
    if "keys" in saved and not DataKeys.from_dict(saved["keys"]).reads_like(cfg.keys):
        changed.append(f"dataset keys {DataKeys.from_dict(saved['keys']).describe()} there, {cfg.keys.describe()} here")
    if changed:
        raise InputError(f"--resume={cfg.resume}: the run was started with other settings ({'; '.join(changed)}); "
                         "pass the checkpoint's values as flags (a run started before 2026-12-18 without recipe flags "
                         "used DecisionNCE's: --recipe=decisionnce)")


class LogitScale(torch.nn.Module):
    """A learned temperature kept as log(scale), clamped to at most ``cap`` (CLIP's parameterisation)."""

    def __init__(self, init: float, cap: float = 100.0) -> None:
        super().__init__()
        self.log_scale = torch.nn.Parameter(torch.tensor(float(init)).log())
        self.cap = cap

    def forward(self) -> torch.Tensor:
        return self.log_scale.exp().clamp(max=self.cap)


def pretrain(cfg: PretrainConfig) -> Path:
    info = init_distributed()
    configure_threads(cfg.threads)
    seed_everything(cfg.seed)
    warn_if_emulated_bf16(cfg.bf16, info.device)
    run_dir = shared_run_dir(lambda: make_run_dir("pretrain", cfg), info)

    dataset = build_dataset(cfg)
    start_step = 0
    if cfg.resume:
        ckpt = resolve_checkpoint(cfg.resume)
        encoder = MultimodalEncoder.load(ckpt / "encoder")
        state = load_training_state(ckpt)
        start_step = int(state["step"])
        check_resume_settings(cfg, state.get("config"))
    else:
        encoder = MultimodalEncoder(cfg.encoder)
    encoder.to(info.device)
    if cfg.channels_last:
        encoder.visual_tower.to(memory_format=torch.channels_last)
    texts = sorted({r.instruction for source in dataset.sources for r in source})
    with torch.no_grad():
        text_table = torch.cat([encoder.encode_text(texts[i:i + 256]) for i in range(0, len(texts), 256)])
    text_index = {t: i for i, t in enumerate(texts)}
    task_index = {t: i for i, t in enumerate(sorted({r.task for source in dataset.sources for r in source}))}
    if cfg.center_text:
        text_table = text_table - text_table.mean(dim=0, keepdim=True)

    visual = encoder.visual_tower
    model = torch.nn.parallel.DistributedDataParallel(visual) if info.enabled else visual
    decay = [p for n, p in visual.named_parameters() if p.ndim > 1]
    no_decay = [p for n, p in visual.named_parameters() if p.ndim <= 1]
    scale = LogitScale(cfg.logit_scale).to(info.device)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    if cfg.learn_logit_scale:  # one scalar, identical on every rank (same gradient after the all-gather)
        groups.append({"params": list(scale.parameters()), "weight_decay": 0.0})
    optimizer = torch.optim.AdamW(groups, lr=cfg.lr, fused=info.device.type == "cpu" or None)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_at(s, cfg))
    if cfg.resume:
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["rng"]["torch"])
        if "logit_scale" in state:
            scale.load_state_dict(state["logit_scale"])

    sampler = StepBatchSampler(start_step, cfg.steps, cfg.batch_size, info.rank, info.world)
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, num_workers=cfg.num_workers,
                                         persistent_workers=cfg.num_workers > 0)
    loggers = Loggers(run_dir, cfg.name, asdict(cfg), cfg.tensorboard, cfg.wandb, info.is_main)
    progress = TrainingProgress("pretrain", cfg.steps, start_step, cfg.log_every, loggers, cfg.progress and info.is_main)
    step = start_step

    def write_checkpoint(folder: Path) -> None:
        encoder.save(folder / "encoder")
        save_training_state(folder, {"step": step, "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                                     "rng": rng_state(), "config": json.dumps(asdict(cfg), default=str),
                                     "logit_scale": scale.state_dict()})

    model.train()
    for batch in loader:
        frames = batch["frames"].to(info.device)  # (b, 2, 3, S, S)
        ids = torch.tensor([text_index[t] for t in batch["text"]], device=text_table.device)
        text = text_table[ids]
        task_ids = torch.tensor([task_index[t] for t in batch["task"]], device=ids.device) if cfg.mask_same_task else None
        loss = contrastive_loss(model, encoder, frames, text, info, cfg.loss,
                                scale() if cfg.learn_logit_scale else cfg.logit_scale, cfg.bf16, cfg.channels_last,
                                text_ids=ids if cfg.mask_same_instruction else None, task_ids=task_ids)
        b = frames.shape[0]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        step += 1
        progress.update(step, b * info.world, loss, scheduler.get_last_lr()[0],
                        {"logit_scale": float(scale().detach())} if cfg.learn_logit_scale else None)
        if info.is_main and (step % cfg.save_every == 0 or step == cfg.steps):
            save_checkpoint(run_dir, step, write_checkpoint)
    progress.close(run_dir if info.is_main else None)
    if info.is_main:
        encoder.save(run_dir / "encoder")
        print0(f"encoder -> {run_dir / 'encoder'} (identity {encoder.identity.checksum})")
    if info.enabled:
        torch.distributed.barrier()
    return run_dir
