"""Configuration of the Robo-MUTUAL policy, with the official recipe (``paper``) and a CPU profile (``cpu``).

``paper`` matches the released recipe (ResNet34 on two 128 px views, FiLM on every residual block, residual
MLP 3x256, DDPM with T=25 VP steps, chunk 6, Adam 3e-4, 2000 warm-up steps then cosine, batch 64).
``cpu`` keeps the diffusion, the FiLM conditioning and the denoiser but swaps the ResNets for a small FiLM CNN
(``convnet``) on 64 px views (bf16 autocast where the CPU computes bf16 natively), so that it trains several
times more steps in the same time on a 2-core machine, and gives the goal more weight: a learned projection with
LayerNorm before FiLM, the goal also fed to the denoiser, and goal dropout to a learned null goal (the "no prompt" input of the blind control).
``cpu_frozen`` keeps that goal path but sees the views through the pretrained encoder's own ResNet, frozen and cut
after layer3 (its spatial map kept), with a trainable head per view: the tower's features are computed once per
training frame, so a training step costs an MLP step (docs/ladder.md: frozen features).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from robomutual.errors import InputError
from robomutual.gap.reducer import GapConfig
from robomutual.presets import apply_preset, records_explicit_fields
from robomutual.runtime import native_bf16

BACKBONES = ("resnet18", "resnet34", "convnet", "frozen")
FROZEN_ARCHS = ("resnet18", "resnet34", "resnet50")
FROZEN_LAYERS = ("layer2", "layer3", "layer4")
MODALITIES = ("visual", "text", "both", "labelled")
HEADS = ("ddpm", "flow", "regression")  # robomutual.policy.heads
PREDICTIONS = ("epsilon", "sample", "v_prediction")  # diffusers' prediction_type names


@records_explicit_fields
@dataclass
class PolicyConfig:
    # cpu | cpu_frozen | cpu_resnet | paper | custom: a named profile sets the fields it lists (see PROFILES) that the caller did not set
    # (--policy.goal_dropout=0 with the cpu profile is 0). dataclasses.replace passes every field, so replacing
    # `profile` alone applies nothing: build a new PolicyConfig(profile=...) instead.
    profile: str = "cpu"
    # resnet18 | resnet34 (FiLM after every block, average pooled) | convnet (FiLMConvNet, spatial layout kept) |
    # frozen (the encoder's own torchvision ResNet, frozen, cut after `frozen_layer`, + a FiLM head per view)
    backbone: str = "resnet18"
    # frozen backbone: the encoder tower's architecture (set from the encoder when training) and where it is cut
    frozen_arch: str = "resnet18"
    # frozen backbone: the last ResNet stage kept (layer2 | layer3 | layer4); its map is what the heads read.
    frozen_layer: str = "layer3"
    # frozen backbone: FiLM the map's channels by the goal before the head's projection (besides the head's FiLM)
    frozen_map_film: bool = False
    # Square size the camera views are resized to before the image encoder.
    image_size: int = 64
    feature_dim: int = 512  # per view (ResNet18/34 width; convnet projects its flattened map to this)
    conv_widths: tuple[int, ...] = (32, 64, 128, 256)  # convnet stage widths
    film_hidden_mult: int = 4  # FiLM MLP: cond -> mult*C -> 2C
    # Read the wrist camera too (two view encoders); false: the agent view alone. `train` sets it from the dataset's
    # keys (`--keys.wrist=none`: one view).
    wrist_view: bool = True
    # Robot state entries the policy reads; `train` sets it from the dataset (built-in suites: hand xyz + gripper = 4).
    state_dim: int = 4
    # Action entries per step; `train` sets it from the dataset (built-in suites: delta xyz + gripper = 4; LIBERO: 7).
    action_dim: int = 4
    # Actions predicted per call (the action chunk).
    chunk: int = 6
    # The action head (robomutual.policy.heads): ddpm (diffusion with diffusers' DDPM / DDIM, the paper's) | flow
    # (flow matching, Euler steps) | regression (the chunk in one deterministic pass: for unimodal data such as
    # scripted experts; it averages the modes of human demos, docs/method.md)
    head: str = "ddpm"
    # ddpm head: what the network predicts: epsilon (the paper's) | sample (the clean chunk x0) | v_prediction
    prediction: str = "epsilon"
    # flow head: Euler steps from noise to the chunk when acting
    flow_steps: int = 10
    # flow head: how training draws the noise level s: uniform | beta (Beta(1.5, 1), pi0's, noisier levels more often)
    flow_time: str = "uniform"
    # regression head: mse | l1 (ACT's)
    regression_loss: str = "mse"
    # Width of the residual-MLP denoiser.
    mlp_width: int = 256
    # Residual blocks of the denoiser.
    mlp_blocks: int = 3
    # Hidden width of a residual block, as a multiple of mlp_width.
    mlp_expansion: int = 4
    # Dropout at the start of every residual block.
    dropout: float = 0.1
    # Random Fourier features of the diffusion step (IDQL's time embedding).
    time_fourier_dim: int = 32
    # Standard deviation of those features' frequencies.
    time_fourier_std: float = 0.2
    # Width of the time embedding after its MLP.
    time_dim: int = 256
    # DDPM training steps T (and the steps the ddpm sampler takes).
    diffusion_steps: int = 25
    # noise draws per training sample: the denoiser sees `noise_samples` (noise, t) pairs per image encoding
    noise_samples: int = 1
    # Noise schedule: the continuous VP-SDE's beta at normalised time 0 (IDQL's; the discrete betas are ~beta / T).
    beta_min: float = 0.1
    # Noise schedule: the continuous VP-SDE's beta at normalised time 1.
    beta_max: float = 10.0
    # ddpm (ancestral, all T steps) | ddim (with `ddim_steps`)
    sampler: str = "ddpm"
    # Steps the ddim sampler takes (at most diffusion_steps).
    ddim_steps: int = 10
    # goal conditioning: which prompt modality the policy trains on, and how the gap is closed. labelled: each demo's
    # goal is its instruction where it is labelled and its visual goal otherwise (partially labelled data: a demo
    # is labelled when its instruction is non-empty and the seeded rule of `text_fraction` keeps it)
    train_modality: str = "visual"
    # train_modality=labelled: the share of each task's demos with an instruction that keep it (the others train on
    # their visual goals), chosen by a seeded rule (policy.data.labelled_demos: the training seed and the demos'
    # names) and recorded in the checkpoint. 1.0: every demo with an instruction.
    text_fraction: float = 1.0
    gap: GapConfig = field(default_factory=GapConfig)
    # > 0: the reduced goal passes through Linear(->goal_proj_dim) + LayerNorm before FiLM (0: the paper's
    # path, the unit goal vector straight into every FiLM MLP)
    goal_proj_dim: int = 0
    # also feed the (projected) goal to the denoiser's input, not only through FiLM
    goal_to_denoiser: bool = False
    # probability, per training sample, of replacing the goal by a learned null goal; the policy then knows
    # "no prompt" as an input (the blind control) instead of meeting a zero vector it never saw
    goal_dropout: float = 0.0
    # image augmentation at training: rrc (RandomResizedCrop 0.75-1 + ColorJitter, the paper's) | shift | none
    augment: str = "shift"
    # bf16 autocast when training; fp32 unless asked for (the `cpu` profiles turn it on only where the CPU
    # computes bf16 natively: emulated, it ran at 0.47x of fp32 on an AVX512 Xeon without it, docs/results.md)
    bf16: bool = False
    # bf16 also when acting (off: at batch 1 on a CPU, bf16 convolutions are slower than fp32)
    bf16_inference: bool = False
    # channels_last memory format for the convolutions (faster on CPUs with bf16).
    channels_last: bool = True

    def __post_init__(self) -> None:
        apply_preset(self, PROFILES, self.profile, "profile")
        if self.backbone not in BACKBONES:
            raise InputError(f"backbone={self.backbone!r} is not one of {BACKBONES}")
        if self.train_modality not in MODALITIES:
            raise InputError(f"train_modality={self.train_modality!r} is not one of {MODALITIES}")
        if not 0.0 <= float(self.text_fraction) <= 1.0:
            raise InputError(f"text_fraction={self.text_fraction} must be in [0, 1]")
        if self.text_fraction != 1.0 and self.train_modality != "labelled":
            raise InputError(f"text_fraction={self.text_fraction} applies to partially labelled training: add "
                             "--policy.train_modality=labelled")
        if self.sampler not in ("ddpm", "ddim"):
            raise InputError(f"sampler={self.sampler!r} must be 'ddpm' or 'ddim'")
        self._check_head()
        if self.augment not in ("rrc", "shift", "none"):
            raise InputError(f"augment={self.augment!r} must be 'rrc', 'shift' or 'none'")
        if not 0.0 <= self.goal_dropout < 1.0:
            raise InputError(f"goal_dropout={self.goal_dropout} must be in [0, 1)")
        if int(self.goal_proj_dim) < 0:
            raise InputError(f"goal_proj_dim={self.goal_proj_dim} must be >= 0 (0: no projection)")
        if self.backbone == "frozen":
            if self.frozen_arch not in FROZEN_ARCHS or self.frozen_layer not in FROZEN_LAYERS:
                raise InputError(f"frozen_arch={self.frozen_arch!r} / frozen_layer={self.frozen_layer!r} must be one of "
                                 f"{FROZEN_ARCHS} / {FROZEN_LAYERS}")
            if self.augment != "none":
                raise InputError(f"backbone='frozen' caches the tower's features once per training frame, so it cannot "
                                 f"augment images: set augment='none' (got {self.augment!r})")
        if self.backbone == "convnet":
            if not self.conv_widths or any(int(w) < 1 for w in self.conv_widths):
                raise InputError(f"conv_widths={list(self.conv_widths)} must be a non-empty list of positive widths")
            if self.image_size % 2 ** len(self.conv_widths):
                raise InputError(f"image_size={self.image_size} must be divisible by {2 ** len(self.conv_widths)} "
                                 f"for a convnet of {len(self.conv_widths)} stages")
        if not 1 <= self.ddim_steps <= self.diffusion_steps:
            raise InputError(f"ddim_steps={self.ddim_steps} must be in [1, diffusion_steps={self.diffusion_steps}]")
        for name in ("chunk", "diffusion_steps", "mlp_blocks", "image_size", "noise_samples"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"{name}={getattr(self, name)} must be >= 1")

    def _check_head(self) -> None:
        if self.head not in HEADS:
            raise InputError(f"head={self.head!r} is not one of {HEADS}")
        if self.prediction not in PREDICTIONS:
            raise InputError(f"prediction={self.prediction!r} is not one of {PREDICTIONS}")
        if self.flow_time not in ("uniform", "beta"):
            raise InputError(f"flow_time={self.flow_time!r} must be 'uniform' or 'beta'")
        if self.regression_loss not in ("mse", "l1"):
            raise InputError(f"regression_loss={self.regression_loss!r} must be 'mse' or 'l1'")
        if int(self.flow_steps) < 1:
            raise InputError(f"flow_steps={self.flow_steps} must be >= 1")
        # settings of another head are refused rather than ignored
        if self.head != "ddpm" and (self.prediction != "epsilon" or self.sampler != "ddpm"):
            raise InputError(f"prediction={self.prediction!r} / sampler={self.sampler!r} belong to the ddpm head; "
                             f"head={self.head!r} takes neither (leave them at their defaults)")
        if self.head == "regression" and int(self.noise_samples) != 1:
            raise InputError(f"noise_samples={self.noise_samples}: the regression head draws no noise, so every "
                             f"copy of a sample would give the same loss; set noise_samples=1")

    @property
    def acts_in_bf16(self) -> bool:
        """Whether the checkpoint itself asks for bf16 when acting (the default of --bf16=auto on a CPU)."""
        return self.bf16 and self.bf16_inference

    def to_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["gap"] = dict(vars(self.gap))
        out["conv_widths"] = list(self.conv_widths)
        out["profile"] = "custom"  # the resolved values are saved: loading must not re-apply a profile
        return out

    @classmethod
    def from_dict(cls, data: dict) -> PolicyConfig:
        data = dict(data)
        gap = GapConfig(**data.pop("gap"))
        if "conv_widths" in data:
            data["conv_widths"] = tuple(data["conv_widths"])
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise InputError(f"unknown policy config keys {sorted(unknown)}")
        return cls(**data, gap=gap)


PROFILES: dict[str, dict] = {
    "custom": {},
    # bf16 only where the CPU has it natively (runtime.native_bf16): emulated, it is 0.4x fp32
    "cpu": {"backbone": "convnet", "image_size": 64, "augment": "shift", "bf16": native_bf16(), "channels_last": True,
            "goal_proj_dim": 256, "goal_to_denoiser": True, "goal_dropout": 0.1},
    # the cpu profile's goal path on the encoder's frozen ResNet (layer3 map, cached features, FiLM of the map's
    # channels: without it the goal check's sibling/own gap halved and visual prompts scored 62 vs 68%, docs/ladder.md);
    # bf16 is not needed for MLP-sized heads
    "cpu_frozen": {"backbone": "frozen", "frozen_layer": "layer3", "frozen_map_film": True, "image_size": 64,
                   "augment": "none",
                   "feature_dim": 256, "bf16": False, "channels_last": True, "goal_proj_dim": 256,
                   "goal_to_denoiser": True, "goal_dropout": 0.1},
    # the previous CPU profile (ResNet18 @ 64, the paper's goal path), kept for comparison
    "cpu_resnet": {"backbone": "resnet18", "image_size": 64, "augment": "shift", "bf16": native_bf16(),
                   "channels_last": True},
    "paper": {"backbone": "resnet34", "image_size": 128, "augment": "rrc", "bf16": False, "channels_last": False,
              "chunk": 6, "mlp_width": 256, "mlp_blocks": 3, "diffusion_steps": 25, "sampler": "ddpm"},
}
