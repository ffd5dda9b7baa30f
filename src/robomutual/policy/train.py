"""``robomutual train``: the goal-conditioned diffusion policy on cached goal embeddings of ONE modality.

    robomutual train --dataset=data/ambiguous_96px --embeddings=<embed run>/embeddings.safetensors \\
        --encoder_dir=<pretrain run>/encoder --policy.train_modality=visual --steps=20000
    torchrun --nproc_per_node=2 -m robomutual.cli train ...      # DDP (gloo on CPU, NCCL on GPUs)

The gap statistics come from ``--gap_stats`` (a file of `robomutual gap fit`, e.g. fitted on the encoder's
corpus, the paper's D_O), else they are fitted on the embedding file (every demo's visual goal, every
instruction); either way they are saved with the policy. Each step draws its batch from a generator seeded by
(seed, step, rank); with ``early_fraction`` > 0 that share of every batch comes from the first
``early_frames`` steps of the demos, where two tasks that start alike differ only in their goal. A policy with a
frozen image tower (``--policy.profile=cpu_frozen``) takes the tower from ``--encoder_dir`` and computes its
features of every training frame once, before the first step.
"""

from __future__ import annotations

import copy
import shutil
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
from robomutual.data.embeddings import EmbeddingSet
from robomutual.data.episodes import dataset_format
from robomutual.data.keys import DataKeys
from robomutual.distributed import init_distributed, print0, shared_run_dir
from robomutual.encoders.multimodal import MultimodalEncoder
from robomutual.errors import IncompatibleError, InputError
from robomutual.gap.reducer import GapReducer
from robomutual.gap.stats import GapStats
from robomutual.policy.augment import augment
from robomutual.policy.checkpoint import checkpoint_policy_config, load_policy, meta_keys, save_policy
from robomutual.policy.configuration import FROZEN_ARCHS, PolicyConfig
from robomutual.policy.data import GOAL_PAIRINGS, ChunkDataset
from robomutual.policy.frames import FRAME_STORES
from robomutual.policy.goal_bank import GoalBank
from robomutual.policy.goal_check import GoalCheck
from robomutual.policy.modeling import RoboMutualPolicy
from robomutual.policy.networks import FrozenViewHead
from robomutual.policy.normalization import MinMax
from robomutual.presets import explicit_fields
from robomutual.runs import RunConfig, make_run_dir
from robomutual.runtime import configure_threads, seed_everything, warn_if_emulated_bf16
from robomutual.training import Loggers, TrainingProgress, ema_decay, update_ema, warmup_cosine


@dataclass
class TrainConfig(RunConfig):
    # Short name for the run; part of the output folder's name.
    name: str = "policy"
    # Folder of episode HDF5 files, or a LeRobotDataset v3 folder.
    dataset: str | None = None
    # Which cameras / state / action of --dataset to read (robomutual.data.keys); saved with the policy, so that
    # evaluation reads its prompt demos the same way. --keys.wrist=none trains a single-view policy.
    keys: DataKeys = field(default_factory=DataKeys)
    # The embedding file of --dataset (from `robomutual embed`).
    embeddings: str | None = None
    # The encoder that produced the embeddings (recorded for inference; its identity must match).
    encoder_dir: str | None = None
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    # Optimiser steps.
    steps: int = 20000
    # Observations per step (each with policy.noise_samples noise draws).
    batch_size: int = 64
    # Peak learning rate (AdamW), after a linear warm-up, then cosine decay to min_lr.
    lr: float = 3e-4
    # AdamW weight decay.
    weight_decay: float = 0.0
    # Linear learning-rate warm-up steps.
    warmup_steps: int = 500
    # Learning rate at the last step.
    min_lr: float = 1e-6
    # Exponential moving average of the weights (0 = off); the EMA weights are what the checkpoint serves.
    ema: float = 0.0
    # > 0: the EMA decay warms up as 1 - (1 + step)^-ema_power, capped at `ema` (diffusion_policy: 0.75)
    ema_power: float = 0.0
    # Gap statistics file (`robomutual gap fit`); default: fitted on --embeddings.
    gap_stats: str | None = None
    # Oversample the first `early_frames` steps of each demo: `early_fraction` of every batch is drawn there.
    early_frames: int = 12
    # Share of every batch drawn from the first early_frames steps of the demos (0: uniform).
    early_fraction: float = 0.0
    # Which demo's visual goal a training frame is paired with. own: its own demo's (the paper's hindsight goal).
    # task: a demo of the same task, drawn per sample (itself included). Evaluation prompts with another demo's
    # goal, so with own goals the policy can read per-episode details (where the goal marker or the puck is) off
    # the goal instead of the scene, and those details are wrong at evaluation (docs/ladder.md: goal pairing).
    goal_pairing: str = "own"
    # memory: every training frame (resized) in RAM, fastest; disk: in files under the run folder, read row by row
    # (the frames' share of memory stays one demo while loading and one batch while training: for datasets bigger
    # than RAM; each DDP process writes its own copy; the files are removed when training ends).
    frame_store: str = "memory"
    # Own-goal vs sibling-goal loss on early frames (see policy.goal_check), every this many steps (0 = off).
    goal_check_every: int = 250
    # Write a resumable checkpoint every this many steps (and at the last).
    save_every: int = 5000
    # Log loss, learning rate and throughput every this many steps.
    log_every: int = 50
    # Checkpoint folder, or a run folder whose checkpoints/last is used: continue exactly from there.
    resume: str | None = None
    # Also log to TensorBoard (the `logging` extra).
    tensorboard: bool = False
    # Also log to Weights & Biases (the `logging` extra).
    wandb: bool = False
    # Show a progress bar.
    progress: bool = True

    def __post_init__(self) -> None:
        if self.frame_store not in FRAME_STORES:
            raise InputError(f"frame_store={self.frame_store!r} is not one of {FRAME_STORES}")
        if self.steps < 1 or self.batch_size < 1:
            raise InputError(f"steps={self.steps} and batch_size={self.batch_size} must be >= 1")
        if not 0.0 <= self.ema < 1.0:
            raise InputError(f"ema={self.ema} must be in [0, 1)")
        if self.ema_power < 0 or (self.ema_power > 0 and self.ema == 0):
            raise InputError(f"ema_power={self.ema_power} must be >= 0, and needs ema > 0 (the largest decay)")
        if self.goal_pairing not in GOAL_PAIRINGS:
            raise InputError(f"goal_pairing={self.goal_pairing!r} is not one of {GOAL_PAIRINGS}")
        if self.goal_pairing != "own" and self.policy.train_modality == "text":
            raise InputError(f"goal_pairing={self.goal_pairing!r} pairs visual goals, and a text-trained policy has "
                             "none: drop it, or train on visual goals")
        if not 0.0 <= self.early_fraction < 1.0 or self.early_frames < 1:
            raise InputError(f"early_fraction={self.early_fraction} must be in [0, 1) and early_frames="
                             f"{self.early_frames} >= 1")


def label_training_demos(cfg: TrainConfig, data: ChunkDataset, resumed_meta: dict | None, announce: bool
                         ) -> list[str] | None:
    """Partially labelled training (``--policy.train_modality=labelled``): mark the demos that keep their
    instruction (``policy.data.labelled_demos``: the fraction, the training seed and the demos' names), refuse a
    resumed run whose labelled demos would differ from its checkpoint's (``resumed_meta``: the config.json that
    load_policy read), and return their names (None otherwise)."""
    if cfg.policy.train_modality != "labelled":
        return None
    names = data.label_demos(cfg.policy.text_fraction, cfg.seed)
    if resumed_meta is not None:
        recorded = resumed_meta.get("labelled_demos")
        if recorded != names:
            raise InputError(f"--resume={cfg.resume}: its checkpoint trained with other labelled demos than this run "
                             f"would ({len(recorded or [])} recorded, {len(names)} now: another --seed or dataset); "
                             "resume with the run's seed and dataset")
    if announce:
        have = sum(data.demo_has_instruction)
        print(f"labelled training: {len(names)} of {len(data.demo_names)} demos keep their instruction "
              f"(text_fraction={cfg.policy.text_fraction:g} of the {have} with one, seed {cfg.seed}); the others "
              "train on their visual goals", flush=True)
    return names


def configure_frozen_tower(pcfg: PolicyConfig, encoder: MultimodalEncoder | None) -> None:
    """A frozen backbone is the encoder's own tower: take its architecture and input size from ``encoder``."""
    if pcfg.backbone != "frozen":
        return
    if encoder is None:
        raise InputError("backbone='frozen' uses the encoder's visual tower: pass --encoder_dir=<pretrain run>/encoder")
    arch, size = encoder.config.visual, int(encoder.config.image_size)
    if arch not in FROZEN_ARCHS:
        raise IncompatibleError(f"backbone='frozen' needs a torchvision ResNet tower {FROZEN_ARCHS}; the encoder's is "
                                f"{arch!r}: pick another --policy.backbone")
    if "image_size" in explicit_fields(pcfg) and pcfg.image_size != size:
        raise InputError(f"--policy.image_size={pcfg.image_size}, but the frozen tower was trained at the encoder's "
                         f"image_size={size}: leave --policy.image_size unset (it follows the encoder)")
    pcfg.frozen_arch, pcfg.image_size = arch, size


# policy fields a run derives from its data (and a profile's name, which is resolved into the fields); a frozen
# tower's architecture and image size follow its encoder
DERIVED_POLICY_FIELDS = frozenset({"profile", "action_dim", "state_dim", "wrist_view"})
FROZEN_TOWER_FIELDS = frozenset({"frozen_arch", "image_size"})


def check_resumed_policy(given: PolicyConfig, saved: PolicyConfig, resume: str) -> None:
    """Refuse a --resume whose --policy.* flags ask for another policy than the checkpoint holds (another head, a
    changed chunk...): the run continues the checkpoint's, so a changed setting would be silently dropped. Values
    are compared as the checkpoint saves them (a grid file's list of conv_widths is the saved tuple)."""
    derived = DERIVED_POLICY_FIELDS | (FROZEN_TOWER_FIELDS if saved.backbone == "frozen" else frozenset())
    ours, theirs = given.to_dict(), saved.to_dict()
    changed = sorted(name for name in explicit_fields(given) - derived if ours[name] != theirs[name])
    if changed:
        said = ", ".join(f"{name}={ours[name]!r} (the checkpoint's: {theirs[name]!r})" for name in changed)
        raise InputError(f"--resume={resume} continues the checkpoint's policy, but the command asks for {said}: "
                         "drop those flags, or train a new run without --resume")


def cache_frozen_features(model: RoboMutualPolicy, data: ChunkDataset, fit_standardization: bool,
                          device: torch.device | str = "cpu", progress: bool = True) -> None:
    """The frozen tower's features of every training frame, computed once into ``data``; on a fresh policy also the
    heads' per-feature standardisation (a resumed policy keeps the statistics its checkpoint saved)."""
    data.cache_view_features(lambda frames: model.view_inputs(frames.to(device)), progress=progress)
    if fit_standardization:
        for head, feats in ((model.agent_encoder, data.agent_features), (model.wrist_encoder, data.wrist_features)):
            if head is None:
                continue
            if not isinstance(head, FrozenViewHead):
                raise InputError(f"a frozen tower needs frozen view heads, got {type(head).__name__}")
            head.fit_standardization(feats)


def build_policy(cfg: TrainConfig, data: ChunkDataset, encoder: MultimodalEncoder | None = None,
                 stats: GapStats | None = None) -> RoboMutualPolicy:
    """A fresh policy for ``data`` whose reducer uses ``stats`` (``resolve_inputs`` loads cfg.gap_stats; without
    either they are fitted on the training embeddings); a frozen backbone copies ``encoder``'s tower (configured by
    ``configure_frozen_tower``). Run ``cache_frozen_features`` on a frozen-backbone policy before its first step."""
    emb = data.embeddings
    if stats is None:
        stats = gap_stats_of(cfg, emb)
    if stats is None:
        stats = GapStats.fit(emb.visual, emb.text, encoder=emb.encoder)
    action_norm = MinMax.fit(data.actions, "action")
    state_norm = MinMax.fit(data.state, "state")
    pcfg = cfg.policy
    pcfg.action_dim, pcfg.state_dim = data.actions.shape[1], data.state.shape[1]
    model = RoboMutualPolicy(pcfg, GapReducer(pcfg.gap, stats), action_norm, state_norm)
    if model.tower is not None:
        if encoder is None:
            raise InputError("backbone='frozen' copies the encoder's visual tower: pass the encoder to build_policy "
                             "(train loads it from --encoder_dir)")
        model.tower.load_backbone(encoder.visual_tower.backbone)
    return model


@dataclass
class Resumed:
    """What ``--resume`` continues: the checkpoint, its served policy, its training state and its config.json."""

    checkpoint: Path
    model: RoboMutualPolicy
    state: dict
    meta: dict

    @property
    def step(self) -> int:
        return int(self.state["step"])


@dataclass
class RunInputs:
    """What a training run reads before it makes its folder, each loaded and checked once (``resolve_inputs``)."""

    embeddings: EmbeddingSet
    encoder: MultimodalEncoder | None
    resumed: Resumed | None
    gap_stats: GapStats | None = None  # --gap_stats, loaded for a fresh policy (a resumed one keeps its reducer)


def gap_stats_of(cfg: TrainConfig, embeddings: EmbeddingSet) -> GapStats | None:
    """The statistics ``--gap_stats`` names, refused where another encoder made them than the embeddings'."""
    return GapStats.load(cfg.gap_stats, expected_encoder=embeddings.encoder) if cfg.gap_stats else None


def resume_from(cfg: TrainConfig, embeddings: EmbeddingSet) -> Resumed:
    """The checkpoint ``cfg.resume`` names, refused where the command asks for another policy or other data keys."""
    ckpt = resolve_checkpoint(cfg.resume)
    check_resumed_policy(cfg.policy, checkpoint_policy_config(ckpt), cfg.resume)
    if not meta_keys(ckpt).reads_like(cfg.keys):
        raise InputError(f"--resume={cfg.resume}: the run read its dataset with {meta_keys(ckpt).describe()}, this "
                         f"command with {cfg.keys.describe()}; pass the run's keys")
    model, meta = load_policy(ckpt, expected_encoder=embeddings.encoder)
    return Resumed(ckpt, model, load_training_state(ckpt), meta)


def configure_views(pcfg: PolicyConfig, keys: DataKeys) -> None:
    """A fresh policy reads the views the dataset keys name: a wrist view unless --keys.wrist=none."""
    if "wrist_view" in explicit_fields(pcfg) and pcfg.wrist_view == keys.single_view:
        raise InputError(f"--policy.wrist_view={pcfg.wrist_view} contradicts the dataset keys "
                         f"({keys.describe()}): the views follow the keys; use --keys.wrist=none for one view")
    pcfg.wrist_view = not keys.single_view


def resolve_inputs(cfg: TrainConfig) -> RunInputs:
    """Load what the run reads and settle ``cfg.policy`` once, before any folder is made: a resumed run takes its
    checkpoint's policy config; a fresh one its frozen tower from the encoder and its views from the keys."""
    if not cfg.dataset or not cfg.embeddings:
        raise InputError("--dataset and --embeddings are required (episode folder and its `robomutual embed` file)")
    embeddings = EmbeddingSet.load(cfg.embeddings)
    encoder = None
    if cfg.encoder_dir:
        encoder = MultimodalEncoder.load(cfg.encoder_dir)
        embeddings.encoder.require_same(encoder.identity, f"the encoder in {cfg.encoder_dir}")
    resumed, stats = None, None
    if cfg.resume:
        resumed = resume_from(cfg, embeddings)
        cfg.policy = resumed.model.cfg
    else:
        configure_frozen_tower(cfg.policy, encoder)
        configure_views(cfg.policy, cfg.keys)
        stats = gap_stats_of(cfg, embeddings)
    return RunInputs(embeddings, encoder, resumed, stats)


def training_model(cfg: TrainConfig, inputs: RunInputs, data: ChunkDataset, device: torch.device,
                   progress: bool) -> tuple[RoboMutualPolicy, RoboMutualPolicy | None]:
    """The model the optimizer steps and its EMA copy (None without EMA): fresh, or the resumed checkpoint's (whose
    saved weights are the EMA's when it trained with one, its raw weights kept in the training state)."""
    resumed = inputs.resumed
    served = None
    if resumed is None:
        model = build_policy(cfg, data, inputs.encoder, inputs.gap_stats)
    else:
        model = resumed.model
        if resumed.state.get("raw_model") is not None:
            served = {k: v.clone() for k, v in model.state_dict().items()}
            model.load_state_dict(resumed.state["raw_model"])
    model.to(device).train()
    if cfg.policy.channels_last:
        model.to(memory_format=torch.channels_last)
    if model.tower is not None:
        cache_frozen_features(model, data, resumed is None, device, progress)
    ema = copy.deepcopy(model).eval() if cfg.ema > 0 else None
    if ema is not None and served is not None:
        ema.load_state_dict(served)
    return model, ema


def optimization(cfg: TrainConfig, model: RoboMutualPolicy, device: torch.device, resumed: Resumed | None
                 ) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler]:
    """AdamW over the trainable parameters with warm-up and cosine decay, restored from a resumed run's state."""
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=device.type == "cpu" or None)
    min_ratio = cfg.min_lr / cfg.lr
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: warmup_cosine(s, cfg.steps, cfg.warmup_steps, min_ratio))
    if resumed is not None:
        optimizer.load_state_dict(resumed.state["optimizer"])
        scheduler.load_state_dict(resumed.state["scheduler"])
        torch.set_rng_state(resumed.state["rng"]["torch"])
    return optimizer, scheduler


def train(cfg: TrainConfig) -> Path:
    info = init_distributed()
    configure_threads(cfg.threads)
    seed_everything(cfg.seed)
    inputs = resolve_inputs(cfg)  # every refusal comes before the run folder is made
    embeddings, resumed = inputs.embeddings, inputs.resumed
    if cfg.batch_size % info.world:
        raise InputError(f"batch_size={cfg.batch_size} must be divisible by the number of processes ({info.world})")
    warn_if_emulated_bf16(cfg.policy.bf16, info.device)
    run_dir = shared_run_dir(lambda: make_run_dir("train", cfg), info)
    # every process writes its own copy of the frame files: right where ranks share no disk, N copies on one node
    store_dir = run_dir / f"frame_store_rank{info.rank}"
    try:
        data = ChunkDataset.load(cfg.dataset, embeddings, cfg.policy.chunk, cfg.policy.image_size, cfg.keys,
                                 cfg.frame_store, store_dir)
        labelled = label_training_demos(cfg, data, resumed.meta if resumed else None, info.is_main)
        model, ema = training_model(cfg, inputs, data, info.device, cfg.progress and info.is_main)
        net = torch.nn.parallel.DistributedDataParallel(model) if info.enabled else model
        optimizer, scheduler = optimization(cfg, model, info.device, resumed)
        start_step = resumed.step if resumed else 0

        loggers = Loggers(run_dir, cfg.name, asdict(cfg), cfg.tensorboard, cfg.wandb, info.is_main)
        progress = TrainingProgress("train", cfg.steps, start_step, cfg.log_every, loggers, cfg.progress and info.is_main)
        local_batch = cfg.batch_size // info.world
        step = start_step

        # every training demo's goal in both modalities: where prompts of the other modality can be projected
        # with the projection temperatures the rule picks on them (goal_bank.choose_temperature), recorded
        goal_bank = GoalBank.from_rows(data.embeddings, list(zip(data.demo_goal_row.tolist(),
                                                                 data.demo_text_row.tolist(), strict=True)))
        if data.demo_labelled is not None:  # which goal each demo trained on: what projection maps into
            goal_bank.labelled = data.demo_labelled.tolist()
        goal_bank = goal_bank.with_temperatures(model)

        def write(folder: Path) -> None:
            serve = ema if ema is not None else model
            save_policy(folder, serve, serve.state_dict(), embeddings.encoder, cfg.encoder_dir,
                        {"dataset": cfg.dataset, "embeddings": cfg.embeddings, "step": step,
                         "data_keys": cfg.keys.to_dict(), "data_format": dataset_format(cfg.dataset),
                         **({"labelled_demos": labelled} if labelled is not None else {})}, goal_bank)
            save_training_state(folder, {"step": step, "optimizer": optimizer.state_dict(),
                                         "scheduler": scheduler.state_dict(), "rng": rng_state(),
                                         "raw_model": model.state_dict() if ema is not None else None})

        early_rows = data.early_frames(cfg.early_frames)
        num_early = round(local_batch * cfg.early_fraction)
        check = (GoalCheck(data, cfg.policy.train_modality, seed=cfg.seed)
                 if cfg.goal_check_every > 0 and info.is_main and len(set(data.demo_task)) > 1 else None)
        while step < cfg.steps:
            g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step * 131 + info.rank)
            indices = torch.randint(0, len(data), (local_batch,), generator=g)
            if num_early:
                indices[:num_early] = early_rows[torch.randint(0, len(early_rows), (num_early,), generator=g)]
            batch = data.batch(indices, cfg.policy.train_modality, generator=g, goal_pairing=cfg.goal_pairing)
            if "agent" in batch:  # (a frozen tower's batches carry cached features, never augmented)
                batch["agent"] = augment(batch["agent"], cfg.policy.augment, g)
                if "wrist" in batch:
                    batch["wrist"] = augment(batch["wrist"], cfg.policy.augment, g)
            batch = {k: v.to(info.device) for k, v in batch.items()}
            loss = net(batch, g)  # forward() is compute_loss: DDP's gradient hooks need the call to go through it
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            if ema is not None:  # `step` optimizer steps were taken before this one
                update_ema(ema, model, ema_decay(step, cfg.ema, cfg.ema_power))
            step += 1
            extra = None
            if check is not None and progress.due(step) and (step % cfg.goal_check_every == 0 or step == cfg.steps):
                extra = check(ema if ema is not None else model)
            progress.update(step, local_batch * info.world, loss, scheduler.get_last_lr()[0], extra)
            if info.is_main and (step % cfg.save_every == 0 or step == cfg.steps):
                save_checkpoint(run_dir, step, write)
        progress.close(run_dir if info.is_main else None)
    finally:
        # a copy of the dataset's frames, not an output: removed however training ends
        shutil.rmtree(store_dir, ignore_errors=True)
    if info.is_main:
        print0(f"policy -> {run_dir / 'checkpoints' / 'last'}")
    if info.enabled:
        torch.distributed.barrier()
    return run_dir

